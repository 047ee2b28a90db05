// The bridge's core (../crowdpilot_bridge/bridge_core.cpp) on a Linux host: the board's serial port
// is a pseudo-terminal that this program creates, the receiver and the clock are simulated, and a
// test (or a person) drives both over stdin/stdout. What runs here is the firmware's own logic;
// only the interrupts, the PWM timer and the UART are replaced.
//
//   g++ -std=c++11 -O2 -I firmware/crowdpilot_bridge -o bridge_host firmware/host/bridge_host.cpp
//       firmware/crowdpilot_bridge/bridge_core.cpp
//   bridge_host [--clock sim|real] [--start-ms MS] [--steer MIN,NEUTRAL,MAX] [--throttle MIN,NEUTRAL,MAX]
//               [--cap US] [--throttle-reversed]
//
// Limits default to bridge_config.h's. The first line out is "PORT <path>": open that path as the
// board's serial port (e.g. crowdpilot.robot.bridge.Bridge.open). Then, on stdout:
//   OUT <t_ms> <mode> <steer_us> <throttle_us> <flags>   the outputs, mode or flags changed
//   RX <t_ms> <hex>          a line from the host, every byte of it including the '\n'
//   TX <t_ms> <text>         a line the board sent (without the '\n')
//   AT / SYNC / STATE / ERR  answers to the commands below
// Commands on stdin, one a line:
//   rc <steer_us> <throttle_us> <mode_us>   the receiver sends these pulses every 20 ms from now on
//   rc off                                  the receiver goes silent
//   pulse <channel> <us>                    one pulse now on channel 0 (steer), 1 (throttle) or 2 (mode)
//   advance <ms>                            sim clock: run that many 1 ms loop iterations -> "AT <t>"
//   sync <type> <n>                         wait (real time, up to 5 s) until n host lines starting
//                                           with <type> ('*': any) have arrived in all -> "SYNC <t> <n>"
//   noise <hex>                             write these raw bytes to the host, as line noise would
//   state                                   -> "STATE <t> <mode> <steer> <throttle> <flags> <bad_checksum>
//                                               <bad_format> <too_long> <repeated> <dropped_output>"
//   quit
// With the sim clock, bytes from the host are read only between commands and take the clock's
// time then, so a test's timings are exact; with the real clock the loop runs every millisecond.
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <string>

#include "bridge_config.h"
#include "bridge_core.h"

namespace {

const uint32_t kRcFrameMs = 20;
const int kSyncTimeoutMs = 5000;

struct Receiver {
  bool on = false;
  uint16_t width_us[bridge::kChannels] = {0, 0, 0};
  uint32_t next_ms = 0;
};

struct Sync {
  bool waiting = false;
  char type = '*';
  unsigned long want = 0;
  uint64_t deadline_ms = 0;
};

uint64_t monotonic_ms() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return static_cast<uint64_t>(ts.tv_sec) * 1000u + static_cast<uint64_t>(ts.tv_nsec) / 1000000u;
}

[[noreturn]] void die(const char* what) {
  fprintf(stderr, "bridge_host: %s\n", what);
  exit(2);
}

bool parse_triple(const char* text, uint16_t* a, uint16_t* b, uint16_t* c) {
  unsigned x, y, z;
  char end;
  if (sscanf(text, "%u,%u,%u%c", &x, &y, &z, &end) != 3 || x > 65535 || y > 65535 || z > 65535) return false;
  *a = static_cast<uint16_t>(x);
  *b = static_cast<uint16_t>(y);
  *c = static_cast<uint16_t>(z);
  return true;
}

class Host {
 public:
  Host(const bridge::Limits& limits, bool sim, uint32_t start_ms)
      : core_(limits), sim_(sim), origin_ms_(monotonic_ms()), start_ms_(start_ms), now_ms_(start_ms) {
    for (int i = 0; i < 256; ++i) rx_count_[i] = 0;
  }

  void open_port() {
    master_ = posix_openpt(O_RDWR | O_NOCTTY);
    if (master_ < 0 || grantpt(master_) != 0 || unlockpt(master_) != 0) die("cannot create a pseudo-terminal");
    const char* name = ptsname(master_);
    if (name == nullptr) die("cannot name the pseudo-terminal");
    port_ = name;
    // hold the slave end open, raw, for the whole run: the port survives a host that closes it,
    // and no echo ever sends the board's reports back to it
    slave_ = open(name, O_RDWR | O_NOCTTY);
    if (slave_ < 0) die("cannot open the pseudo-terminal's slave end");
    termios raw;
    tcgetattr(slave_, &raw);
    cfmakeraw(&raw);
    tcsetattr(slave_, TCSANOW, &raw);
    fcntl(master_, F_SETFL, fcntl(master_, F_GETFL) | O_NONBLOCK);
    printf("PORT %s\n", port_.c_str());
    fflush(stdout);
  }

  void run() {
    core_.begin(now_ms_);
    flush_output();
    report_outputs();
    while (true) {
      pollfd fds[2] = {{STDIN_FILENO, POLLIN, 0}, {master_, POLLIN, 0}};
      const int timeout = (!sim_ || sync_.waiting) ? 1 : -1;
      if (poll(fds, 2, timeout) < 0 && errno != EINTR) die("poll failed");
      if (!sim_) now_ms_ = start_ms_ + static_cast<uint32_t>(monotonic_ms() - origin_ms_);
      if (fds[1].revents & POLLIN) read_port();
      if (sync_.waiting) check_sync();
      if (!sim_) step();
      if ((fds[0].revents & (POLLIN | POLLHUP)) && !read_commands()) stdin_closed_ = true;
      if (!sync_.waiting && !run_commands()) return;
    }
  }

 private:
  // One loop iteration of the board at now_ms_.
  void step() {
    if (receiver_.on && static_cast<int32_t>(now_ms_ - receiver_.next_ms) >= 0) {
      for (uint8_t c = 0; c < bridge::kChannels; ++c) core_.on_pulse(c, receiver_.width_us[c], now_ms_);
      receiver_.next_ms += kRcFrameMs;
    }
    core_.tick(now_ms_);
    flush_output();
    report_outputs();
  }

  void read_port() {
    uint8_t buf[512];
    while (true) {
      const ssize_t n = read(master_, buf, sizeof buf);
      if (n <= 0) return;  // EAGAIN: all read; EIO: no host has the port open
      for (ssize_t i = 0; i < n; ++i) {
        core_.on_byte(buf[i], now_ms_);
        rx_line_ += static_cast<char>(buf[i]);
        if (buf[i] == '\n' || rx_line_.size() >= 1024) log_rx();
      }
    }
  }

  void log_rx() {
    std::string hex;
    static const char digits[] = "0123456789abcdef";
    for (size_t i = 0; i < rx_line_.size(); ++i) {
      const uint8_t b = static_cast<uint8_t>(rx_line_[i]);
      hex += digits[b >> 4];
      hex += digits[b & 0x0F];
    }
    printf("RX %u %s\n", now_ms_, hex.c_str());
    fflush(stdout);
    ++rx_count_[static_cast<uint8_t>(rx_line_[0])];
    ++rx_total_;
    rx_line_.clear();
  }

  void flush_output() {
    uint8_t buf[bridge::kOutboxSize];
    while (core_.has_output()) {
      const uint16_t n = core_.output_size();
      for (uint16_t i = 0; i < n; ++i) buf[i] = core_.output_at(i);
      const ssize_t written = write(master_, buf, n);
      if (written <= 0) return;  // the host's side is full: the board's outbox keeps it
      core_.pop_output(static_cast<uint16_t>(written));
      for (ssize_t i = 0; i < written; ++i) {
        if (buf[i] == '\n') {
          printf("TX %u %s\n", now_ms_, tx_line_.c_str());
          tx_line_.clear();
        } else {
          tx_line_ += static_cast<char>(buf[i]);
        }
      }
      fflush(stdout);
    }
  }

  void report_outputs() {
    const char mode = static_cast<char>(core_.mode());
    if (mode == last_mode_ && core_.steer_out_us() == last_steer_ && core_.throttle_out_us() == last_throttle_ &&
        core_.flags() == last_flags_) {
      return;
    }
    last_mode_ = mode;
    last_steer_ = core_.steer_out_us();
    last_throttle_ = core_.throttle_out_us();
    last_flags_ = core_.flags();
    printf("OUT %u %c %u %u %02X\n", now_ms_, mode, last_steer_, last_throttle_, last_flags_);
    fflush(stdout);
  }

  void check_sync() {
    const unsigned long have = sync_.type == '*' ? rx_total_ : rx_count_[static_cast<uint8_t>(sync_.type)];
    if (have >= sync_.want) {
      printf("SYNC %u %lu\n", now_ms_, have);
    } else if (monotonic_ms() >= sync_.deadline_ms) {
      printf("ERR sync: %lu of %lu lines after %d ms\n", have, sync_.want, kSyncTimeoutMs);
    } else {
      return;
    }
    fflush(stdout);
    sync_.waiting = false;
  }

  // false: stdin is closed
  bool read_commands() {
    char buf[4096];
    const ssize_t n = read(STDIN_FILENO, buf, sizeof buf);
    if (n <= 0) return false;
    command_ += std::string(buf, static_cast<size_t>(n));
    return true;
  }

  // The commands read so far, up to a sync that has to wait; false: stop (quit, or stdin closed).
  bool run_commands() {
    size_t eol;
    while (!sync_.waiting && (eol = command_.find('\n')) != std::string::npos) {
      const std::string line = command_.substr(0, eol);
      command_.erase(0, eol + 1);
      if (!run_command(line)) return false;
    }
    return sync_.waiting || !stdin_closed_;
  }

  bool run_command(const std::string& line) {
    unsigned a, b, c;
    char type;
    unsigned long count;
    const char* s = line.c_str();
    if (line == "quit") return false;
    if (line == "state") {
      printf("STATE %u %c %u %u %02X %u %u %u %u %u\n", now_ms_, static_cast<char>(core_.mode()),
             core_.steer_out_us(), core_.throttle_out_us(), core_.flags(), core_.bad_checksum(), core_.bad_format(),
             core_.too_long(), core_.repeated(), core_.dropped_output());
    } else if (line == "rc off") {
      receiver_.on = false;
    } else if (sscanf(s, "rc %u %u %u", &a, &b, &c) == 3 && a < 65536 && b < 65536 && c < 65536) {
      const bool was_on = receiver_.on;
      receiver_.width_us[0] = static_cast<uint16_t>(a);
      receiver_.width_us[1] = static_cast<uint16_t>(b);
      receiver_.width_us[2] = static_cast<uint16_t>(c);
      receiver_.on = true;
      if (!was_on) receiver_.next_ms = now_ms_ + 1;  // the first frame with the next iteration
    } else if (sscanf(s, "pulse %u %u", &a, &b) == 2 && a < bridge::kChannels && b < 65536) {
      core_.on_pulse(static_cast<uint8_t>(a), static_cast<uint16_t>(b), now_ms_);
    } else if (sscanf(s, "advance %u", &a) == 1) {
      if (!sim_) {
        printf("ERR advance: the clock is real\n");
      } else {
        read_port();
        for (unsigned i = 0; i < a; ++i) {
          ++now_ms_;
          step();
        }
        printf("AT %u\n", now_ms_);
      }
    } else if (sscanf(s, "sync %c %lu", &type, &count) == 2) {
      sync_.waiting = true;
      sync_.type = type;
      sync_.want = count;
      sync_.deadline_ms = monotonic_ms() + kSyncTimeoutMs;
      read_port();
      check_sync();
    } else if (line.compare(0, 6, "noise ") == 0 && line.size() > 6 && line.size() % 2 == 0 &&
               line.find_first_not_of("0123456789abcdefABCDEF", 6) == std::string::npos) {
      flush_output();
      std::string bytes;
      for (size_t i = 6; i + 1 < line.size(); i += 2) {
        bytes += static_cast<char>(strtoul(line.substr(i, 2).c_str(), nullptr, 16));
      }
      if (write(master_, bytes.data(), bytes.size()) != static_cast<ssize_t>(bytes.size())) {
        printf("ERR noise: the host's side is full\n");
      }
    } else {
      printf("ERR unknown command: %s\n", s);
    }
    fflush(stdout);
    return true;
  }

  bridge::Core core_;
  bool sim_;
  uint64_t origin_ms_;
  uint32_t start_ms_, now_ms_;
  int master_ = -1, slave_ = -1;
  bool stdin_closed_ = false;
  std::string port_, rx_line_, tx_line_, command_;
  unsigned long rx_count_[256];
  unsigned long rx_total_ = 0;
  Receiver receiver_;
  Sync sync_;
  char last_mode_ = 0;
  uint16_t last_steer_ = 0, last_throttle_ = 0;
  uint8_t last_flags_ = 0xFF;
};

}  // namespace

int main(int argc, char** argv) {
  bridge::Limits limits = kCarLimits;
  bool sim = true;
  uint32_t start_ms = 0;
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    const char* value = i + 1 < argc ? argv[i + 1] : nullptr;
    if (arg == "--throttle-reversed") {
      limits.throttle_reversed = true;
      continue;
    }
    if (value == nullptr) die(("option " + arg + " needs a value").c_str());
    ++i;
    if (arg == "--clock") {
      if (strcmp(value, "sim") == 0) {
        sim = true;
      } else if (strcmp(value, "real") == 0) {
        sim = false;
      } else {
        die("--clock is sim or real");
      }
    } else if (arg == "--start-ms") {
      start_ms = static_cast<uint32_t>(strtoul(value, nullptr, 10));
    } else if (arg == "--steer") {
      if (!parse_triple(value, &limits.steer_min_us, &limits.steer_neutral_us, &limits.steer_max_us)) {
        die("--steer needs MIN,NEUTRAL,MAX in microseconds");
      }
    } else if (arg == "--throttle") {
      if (!parse_triple(value, &limits.throttle_min_us, &limits.throttle_neutral_us, &limits.throttle_max_us)) {
        die("--throttle needs MIN,NEUTRAL,MAX in microseconds");
      }
    } else if (arg == "--cap") {
      limits.throttle_cap_us = static_cast<uint16_t>(strtoul(value, nullptr, 10));
    } else {
      die(("unknown option " + arg).c_str());
    }
  }
  if (!bridge::limits_valid(limits)) {
    die("limits: need min < neutral < max within 500..2500 us, and the cap between the throttle's neutral "
        "and its forward limit");
  }
  Host host(limits, sim, start_ms);
  host.open_port();
  host.run();
  return 0;
}
