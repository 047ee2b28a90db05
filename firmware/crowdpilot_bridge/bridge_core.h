// The crowdpilot bridge's logic, free of any hardware: the line protocol, the mode state machine,
// the watchdogs and the limits. The sketch (crowdpilot_bridge.ino) feeds it the receiver's pulses,
// the host's bytes and the time; the host harness (firmware/host/) does the same with a simulated
// receiver and clock. The protocol is specified in docs/robot.md ("The Arduino bridge").
//
// Plain C++11 with no allocation, no exceptions and no standard library beyond <stdint.h> and
// <stddef.h>, so that avr-g++ (where int is 16 bits) and g++ compile the same file. Times are
// milliseconds from any origin (millis()); every comparison is of differences, so the 49.7-day
// wrap of a 32-bit clock is harmless. Pulses are microseconds.
#ifndef CROWDPILOT_BRIDGE_CORE_H
#define CROWDPILOT_BRIDGE_CORE_H

#include <stddef.h>
#include <stdint.h>

namespace bridge {

const uint8_t kProtocolVersion = 1;

// A valid command holds the outputs this long; then they go neutral. 200 ms, so that with one
// 20 ms servo frame on top the pulse on the wire is neutral within 250 ms of the host's last command.
const uint16_t kCommandTimeoutMs = 200;
// The link counts as lost when no valid line of any kind (command, heartbeat, query) arrived this long.
const uint16_t kHostTimeoutMs = 200;
// A receiver channel is lost when no pulse within the valid range arrived this long (receivers
// send a frame every 10-20 ms).
const uint16_t kRcTimeoutMs = 100;
const uint16_t kRcValidMinUs = 800;
const uint16_t kRcValidMaxUs = 2200;
// The mode switch, with hysteresis so that a pulse near the middle does not flicker the mode.
const uint16_t kModeAutoAboveUs = 1600;
const uint16_t kModeManualBelowUs = 1400;
// In auto, a stick moved this far from its neutral is a takeover; the host gets control back once
// both sticks have stayed inside the band for kResumeAfterMs.
const uint16_t kTakeoverDeflectionUs = 150;
const uint16_t kResumeAfterMs = 500;
const uint16_t kReportPeriodMs = 20;
const uint8_t kLineMax = 48;  // longest host line, without its '\n'
const uint16_t kOutboxSize = 256;

enum Channel { kSteerChannel = 0, kThrottleChannel = 1, kModeChannel = 2, kChannels = 3 };

// Who drives, as reported in the R line's mode field.
enum Mode {
  kManual = 'M',    // the mode switch says manual: the transmitter passes through
  kAuto = 'A',      // the host's commands drive (neutral while they are stale or the link is lost)
  kTakeover = 'T',  // switch in auto, but a stick is deflected: the transmitter passes through
  kFailsafe = 'F',  // a receiver channel is lost: neutral, whatever the host says
};

// The R line's flags field, two hex digits.
enum Flag {
  kRcLost = 0x01,        // a receiver channel sent no valid pulse within kRcTimeoutMs
  kHostLost = 0x02,      // no valid line from the host within kHostTimeoutMs (or none yet)
  kCommandStale = 0x04,  // no new command within kCommandTimeoutMs (or none yet)
  kClamped = 0x08,       // the pulse asked for (command or transmitter) was beyond the limits or the cap
  kNotArmed = 0x10,      // switch in auto, but not seen in manual since boot or the last failsafe
};

// Why the board rejected a host line (the E line's reason field).
enum Reject { kRejectNone = 0, kRejectChecksum, kRejectFormat, kRejectLong, kRejectRepeat };

// The pulses the board may output. Compiled into the sketch (bridge_config.h), checked against the
// car config by the host driver on connect. The throttle cap bounds the forward side: above neutral,
// or below it when the throttle is reversed.
struct Limits {
  uint16_t steer_min_us, steer_neutral_us, steer_max_us;
  uint16_t throttle_min_us, throttle_neutral_us, throttle_max_us;
  uint16_t throttle_cap_us;
  bool throttle_reversed;
};

// True when min < neutral < max for each channel, all within 500..2500 us, and the cap lies
// between the throttle's neutral (exclusive) and its forward limit (inclusive).
constexpr bool limits_valid(const Limits& l) {
  return 500 <= l.steer_min_us && l.steer_min_us < l.steer_neutral_us && l.steer_neutral_us < l.steer_max_us &&
         l.steer_max_us <= 2500 && 500 <= l.throttle_min_us && l.throttle_min_us < l.throttle_neutral_us &&
         l.throttle_neutral_us < l.throttle_max_us && l.throttle_max_us <= 2500 &&
         (l.throttle_reversed ? (l.throttle_min_us <= l.throttle_cap_us && l.throttle_cap_us < l.throttle_neutral_us)
                              : (l.throttle_neutral_us < l.throttle_cap_us && l.throttle_cap_us <= l.throttle_max_us));
}

// CRC-8, polynomial 0x07 (x^8 + x^2 + x + 1), initial value 0, not reflected, no final XOR
// (CRC-8/SMBUS: "123456789" gives 0xF4).
uint8_t crc8(const char* data, uint8_t length);

class Core {
 public:
  // `limits` must satisfy limits_valid (the sketch checks it at compile time).
  explicit Core(const Limits& limits);

  // Start: queues the S line (the boot banner) and sets the outputs to neutral.
  void begin(uint32_t now_ms);
  // A pulse of `width_us` finished on receiver `channel` (a Channel) at `now_ms`.
  void on_pulse(uint8_t channel, uint16_t width_us, uint32_t now_ms);
  // One byte from the host.
  void on_byte(uint8_t byte, uint32_t now_ms);
  // Recompute mode and outputs for `now_ms`, and queue the reports that are due. Call it often
  // (every loop); the outputs read below are valid after it.
  void tick(uint32_t now_ms);

  uint16_t steer_out_us() const { return steer_out_us_; }
  uint16_t throttle_out_us() const { return throttle_out_us_; }
  Mode mode() const { return mode_; }
  uint8_t flags() const { return flags_; }

  // The bytes queued for the host, oldest first: output_at(0) .. output_at(output_size() - 1).
  // Take them out with pop_output once sent.
  bool has_output() const { return out_count_ > 0; }
  uint16_t output_size() const { return out_count_; }
  uint8_t output_at(uint16_t i) const { return outbox_[(out_head_ + i) % kOutboxSize]; }
  void pop_output(uint16_t count = 1);

  // Counters, reported in the S line (they wrap at 65536).
  uint16_t bad_checksum() const { return bad_checksum_; }
  uint16_t bad_format() const { return bad_format_; }
  uint16_t too_long() const { return too_long_; }
  uint16_t repeated() const { return repeated_; }
  uint16_t dropped_output() const { return dropped_output_; }

 private:
  void handle_line(uint32_t now_ms);
  void reject(Reject why);
  bool channel_ok(uint8_t channel, uint32_t now_ms) const;
  uint16_t clamp_steer(uint16_t us, bool* clamped) const;
  uint16_t clamp_throttle(uint16_t us, bool* clamped) const;
  bool sticks_deflected() const;
  void queue_line(char* body, uint8_t length);  // appends "*HH\n"; body needs 4 bytes of room
  void queue_report(uint32_t now_ms);
  void queue_status();
  void queue_error(uint32_t now_ms);

  Limits limits_;
  // receiver
  uint16_t rc_width_us_[kChannels];   // the last pulse measured, valid or not
  uint16_t rc_valid_us_[kChannels];   // the last pulse within kRcValidMinUs..kRcValidMaxUs
  uint32_t rc_any_at_ms_[kChannels];  // when the last pulse of any width ended
  uint32_t rc_valid_at_ms_[kChannels];
  bool rc_seen_[kChannels];
  bool rc_valid_seen_[kChannels];
  // host
  char line_[kLineMax];
  uint8_t line_length_;
  bool line_overflow_;
  bool host_seen_;
  uint32_t host_at_ms_;
  bool command_seen_;
  uint32_t command_at_ms_;
  uint16_t command_steer_us_, command_throttle_us_;
  uint16_t command_seq_;  // the last accepted command's seq (0 before the first)
  bool heartbeat_seen_;
  uint16_t heartbeat_seq_;
  // state
  Mode mode_;
  uint8_t flags_;
  bool armed_;                // the switch was seen in manual since boot or the last failsafe
  bool switch_auto_;          // the switch's position, after hysteresis
  bool centred_since_valid_;  // during a takeover: the sticks have been centred since centred_since_ms_
  uint32_t centred_since_ms_;
  uint16_t steer_out_us_, throttle_out_us_;
  uint32_t report_at_ms_;
  bool status_due_;
  Reject error_due_;
  bool error_sent_;
  uint32_t error_at_ms_;
  // counters
  uint16_t bad_checksum_, bad_format_, too_long_, repeated_, dropped_output_;
  // output
  uint8_t outbox_[kOutboxSize];
  uint16_t out_head_, out_count_;
};

}  // namespace bridge

#endif  // CROWDPILOT_BRIDGE_CORE_H
