// The bridge's logic; see bridge_core.h and docs/robot.md ("The Arduino bridge").
#include "bridge_core.h"

namespace bridge {

namespace {

const char kHex[] = "0123456789ABCDEF";

int8_t hex_value(char c) {
  if (c >= '0' && c <= '9') return static_cast<int8_t>(c - '0');
  if (c >= 'A' && c <= 'F') return static_cast<int8_t>(c - 'A' + 10);
  if (c >= 'a' && c <= 'f') return static_cast<int8_t>(c - 'a' + 10);
  return -1;
}

// A field of 1..5 decimal digits whose value fits 16 bits.
bool parse_u16(const char* s, uint8_t length, uint16_t* out) {
  if (length == 0 || length > 5) return false;
  uint32_t v = 0;
  for (uint8_t i = 0; i < length; ++i) {
    if (s[i] < '0' || s[i] > '9') return false;
    v = v * 10 + static_cast<uint32_t>(s[i] - '0');
  }
  if (v > 0xFFFFu) return false;
  *out = static_cast<uint16_t>(v);
  return true;
}

uint8_t put_u16(char* p, uint16_t v) {
  char digits[5];
  uint8_t n = 0;
  do {
    digits[n++] = static_cast<char>('0' + v % 10);
    v = static_cast<uint16_t>(v / 10);
  } while (v != 0);
  for (uint8_t i = 0; i < n; ++i) p[i] = digits[n - 1 - i];
  return n;
}

// Appends ",<v>" at p[*length].
void put_field(char* p, uint8_t* length, uint16_t v) {
  p[(*length)++] = ',';
  *length = static_cast<uint8_t>(*length + put_u16(p + *length, v));
}

bool elapsed(uint32_t now_ms, uint32_t since_ms, uint16_t span_ms) {
  return static_cast<uint32_t>(now_ms - since_ms) >= span_ms;
}

}  // namespace

uint8_t crc8(const char* data, uint8_t length) {
  uint8_t crc = 0;
  for (uint8_t i = 0; i < length; ++i) {
    crc = static_cast<uint8_t>(crc ^ static_cast<uint8_t>(data[i]));
    for (uint8_t bit = 0; bit < 8; ++bit) {
      crc = (crc & 0x80) ? static_cast<uint8_t>((crc << 1) ^ 0x07) : static_cast<uint8_t>(crc << 1);
    }
  }
  return crc;
}

Core::Core(const Limits& limits)
    : limits_(limits),
      line_length_(0),
      line_overflow_(false),
      host_seen_(false),
      host_at_ms_(0),
      command_seen_(false),
      command_at_ms_(0),
      command_steer_us_(limits.steer_neutral_us),
      command_throttle_us_(limits.throttle_neutral_us),
      command_seq_(0),
      heartbeat_seen_(false),
      heartbeat_seq_(0),
      mode_(kFailsafe),
      flags_(kRcLost | kHostLost | kCommandStale),
      armed_(false),
      switch_auto_(false),
      centred_since_valid_(false),
      centred_since_ms_(0),
      steer_out_us_(limits.steer_neutral_us),
      throttle_out_us_(limits.throttle_neutral_us),
      report_at_ms_(0),
      status_due_(false),
      error_due_(kRejectNone),
      error_sent_(false),
      error_at_ms_(0),
      bad_checksum_(0),
      bad_format_(0),
      too_long_(0),
      repeated_(0),
      dropped_output_(0),
      out_head_(0),
      out_count_(0) {
  for (uint8_t c = 0; c < kChannels; ++c) {
    rc_width_us_[c] = 0;
    rc_valid_us_[c] = 0;
    rc_any_at_ms_[c] = 0;
    rc_valid_at_ms_[c] = 0;
    rc_seen_[c] = false;
    rc_valid_seen_[c] = false;
  }
}

void Core::begin(uint32_t now_ms) {
  steer_out_us_ = limits_.steer_neutral_us;
  throttle_out_us_ = limits_.throttle_neutral_us;
  report_at_ms_ = now_ms;
  status_due_ = true;
  tick(now_ms);
}

void Core::on_pulse(uint8_t channel, uint16_t width_us, uint32_t now_ms) {
  if (channel >= kChannels) return;
  rc_width_us_[channel] = width_us;
  rc_any_at_ms_[channel] = now_ms;
  rc_seen_[channel] = true;
  if (width_us >= kRcValidMinUs && width_us <= kRcValidMaxUs) {
    rc_valid_us_[channel] = width_us;
    rc_valid_at_ms_[channel] = now_ms;
    rc_valid_seen_[channel] = true;
  }
}

void Core::on_byte(uint8_t byte, uint32_t now_ms) {
  if (byte == '\n') {
    if (line_length_ > 0 && line_[line_length_ - 1] == '\r' && !line_overflow_) --line_length_;
    if (line_overflow_) {
      reject(kRejectLong);
    } else if (line_length_ > 0) {
      handle_line(now_ms);
    }
    line_length_ = 0;
    line_overflow_ = false;
  } else if (line_length_ < kLineMax) {
    line_[line_length_++] = static_cast<char>(byte);
  } else {
    line_overflow_ = true;
  }
}

void Core::reject(Reject why) {
  switch (why) {
    case kRejectChecksum: ++bad_checksum_; break;
    case kRejectFormat: ++bad_format_; break;
    case kRejectLong: ++too_long_; break;
    case kRejectRepeat: ++repeated_; break;
    case kRejectNone: return;
  }
  error_due_ = why;
}

void Core::handle_line(uint32_t now_ms) {
  const uint8_t n = line_length_;
  // <body>*HH
  if (n < 4 || line_[n - 3] != '*') return reject(kRejectFormat);
  const int8_t hi = hex_value(line_[n - 2]);
  const int8_t lo = hex_value(line_[n - 1]);
  if (hi < 0 || lo < 0) return reject(kRejectFormat);
  const uint8_t body = static_cast<uint8_t>(n - 3);
  if (crc8(line_, body) != static_cast<uint8_t>((hi << 4) | lo)) return reject(kRejectChecksum);

  // the fields between commas: at most 4 (C,<steer>,<throttle>,<seq>)
  uint8_t start[4], length[4];
  uint8_t fields = 0, from = 0;
  for (uint8_t i = 0; i <= body; ++i) {
    if (i == body || line_[i] == ',') {
      if (fields == 4) return reject(kRejectFormat);
      start[fields] = from;
      length[fields] = static_cast<uint8_t>(i - from);
      ++fields;
      from = static_cast<uint8_t>(i + 1);
    } else if (line_[i] == '*') {
      return reject(kRejectFormat);
    }
  }
  if (length[0] != 1) return reject(kRejectFormat);

  uint16_t a, b, seq;
  switch (line_[0]) {
    case 'C':
      if (fields != 4 || !parse_u16(line_ + start[1], length[1], &a) || !parse_u16(line_ + start[2], length[2], &b) ||
          !parse_u16(line_ + start[3], length[3], &seq) || seq == 0) {
        return reject(kRejectFormat);
      }
      // a repeated line (a host replaying a buffer) keeps nothing alive
      if (command_seen_ && seq == command_seq_) return reject(kRejectRepeat);
      command_steer_us_ = a;
      command_throttle_us_ = b;
      command_seq_ = seq;
      command_seen_ = true;
      command_at_ms_ = now_ms;
      break;
    case 'H':
      if (fields != 2 || !parse_u16(line_ + start[1], length[1], &seq) || seq == 0) return reject(kRejectFormat);
      if (heartbeat_seen_ && seq == heartbeat_seq_) return reject(kRejectRepeat);
      heartbeat_seq_ = seq;
      heartbeat_seen_ = true;
      break;
    case 'Q':
      if (fields != 1) return reject(kRejectFormat);
      status_due_ = true;
      break;
    default:
      return reject(kRejectFormat);
  }
  host_seen_ = true;
  host_at_ms_ = now_ms;
}

bool Core::channel_ok(uint8_t channel, uint32_t now_ms) const {
  return rc_valid_seen_[channel] && !elapsed(now_ms, rc_valid_at_ms_[channel], kRcTimeoutMs);
}

uint16_t Core::clamp_steer(uint16_t us, bool* clamped) const {
  uint16_t out = us;
  if (out < limits_.steer_min_us) out = limits_.steer_min_us;
  if (out > limits_.steer_max_us) out = limits_.steer_max_us;
  if (out != us) *clamped = true;
  return out;
}

uint16_t Core::clamp_throttle(uint16_t us, bool* clamped) const {
  uint16_t out = us;
  if (out < limits_.throttle_min_us) out = limits_.throttle_min_us;
  if (out > limits_.throttle_max_us) out = limits_.throttle_max_us;
  if (limits_.throttle_reversed) {
    if (out < limits_.throttle_cap_us) out = limits_.throttle_cap_us;
  } else if (out > limits_.throttle_cap_us) {
    out = limits_.throttle_cap_us;
  }
  if (out != us) *clamped = true;
  return out;
}

bool Core::sticks_deflected() const {
  const int32_t steer = static_cast<int32_t>(rc_valid_us_[kSteerChannel]) - limits_.steer_neutral_us;
  const int32_t throttle = static_cast<int32_t>(rc_valid_us_[kThrottleChannel]) - limits_.throttle_neutral_us;
  return steer > kTakeoverDeflectionUs || -steer > kTakeoverDeflectionUs || throttle > kTakeoverDeflectionUs ||
         -throttle > kTakeoverDeflectionUs;
}

void Core::tick(uint32_t now_ms) {
  const Mode before = mode_;
  uint8_t flags = 0;
  bool rc_ok = true;
  for (uint8_t c = 0; c < kChannels; ++c) rc_ok = rc_ok && channel_ok(c, now_ms);

  if (!rc_ok) {
    flags |= kRcLost;
    mode_ = kFailsafe;
    armed_ = false;  // auto again only after the switch is seen in manual
  } else {
    const uint16_t m = rc_valid_us_[kModeChannel];
    if (m > kModeAutoAboveUs) {
      switch_auto_ = true;
    } else if (m < kModeManualBelowUs) {
      switch_auto_ = false;
    }
    if (!switch_auto_) {
      armed_ = true;
      mode_ = kManual;
    } else if (!armed_) {
      mode_ = kManual;
      flags |= kNotArmed;
    } else if (sticks_deflected()) {
      mode_ = kTakeover;
      centred_since_valid_ = false;
    } else if (mode_ == kTakeover) {
      if (!centred_since_valid_) {
        centred_since_valid_ = true;
        centred_since_ms_ = now_ms;
      }
      if (elapsed(now_ms, centred_since_ms_, kResumeAfterMs)) mode_ = kAuto;
    } else {
      mode_ = kAuto;
    }
  }

  const bool host_lost = !host_seen_ || elapsed(now_ms, host_at_ms_, kHostTimeoutMs);
  const bool stale = !command_seen_ || elapsed(now_ms, command_at_ms_, kCommandTimeoutMs);
  if (host_lost) flags |= kHostLost;
  if (stale) flags |= kCommandStale;

  bool clamped = false;
  uint16_t steer = limits_.steer_neutral_us, throttle = limits_.throttle_neutral_us;
  if (mode_ == kManual || mode_ == kTakeover) {
    steer = clamp_steer(rc_valid_us_[kSteerChannel], &clamped);
    throttle = clamp_throttle(rc_valid_us_[kThrottleChannel], &clamped);
  } else if (mode_ == kAuto && !host_lost && !stale) {
    steer = clamp_steer(command_steer_us_, &clamped);
    throttle = clamp_throttle(command_throttle_us_, &clamped);
  }
  if (clamped) flags |= kClamped;
  steer_out_us_ = steer;
  throttle_out_us_ = throttle;
  flags_ = flags;

  if (status_due_) {
    queue_status();
    status_due_ = false;
  }
  queue_error(now_ms);
  if (mode_ != before || elapsed(now_ms, report_at_ms_, kReportPeriodMs)) {
    queue_report(now_ms);
    report_at_ms_ = now_ms;
  }
}

void Core::queue_line(char* body, uint8_t length) {
  const uint8_t crc = crc8(body, length);
  body[length++] = '*';
  body[length++] = kHex[crc >> 4];
  body[length++] = kHex[crc & 0x0F];
  body[length++] = '\n';
  if (kOutboxSize - out_count_ < length) {
    ++dropped_output_;  // the host is not reading: drop whole lines, never half of one
    return;
  }
  for (uint8_t i = 0; i < length; ++i) {
    outbox_[(out_head_ + out_count_) % kOutboxSize] = static_cast<uint8_t>(body[i]);
    ++out_count_;
  }
}

void Core::pop_output(uint16_t count) {
  if (count > out_count_) count = out_count_;
  out_head_ = static_cast<uint16_t>((out_head_ + count) % kOutboxSize);
  out_count_ = static_cast<uint16_t>(out_count_ - count);
}

void Core::queue_report(uint32_t now_ms) {
  char line[48];
  uint8_t n = 0;
  line[n++] = 'R';
  line[n++] = ',';
  line[n++] = static_cast<char>(mode_);
  for (uint8_t c = 0; c < kChannels; ++c) {
    const bool fresh = rc_seen_[c] && !elapsed(now_ms, rc_any_at_ms_[c], kRcTimeoutMs);
    put_field(line, &n, fresh ? rc_width_us_[c] : 0);
  }
  put_field(line, &n, steer_out_us_);
  put_field(line, &n, throttle_out_us_);
  line[n++] = ',';
  line[n++] = kHex[flags_ >> 4];
  line[n++] = kHex[flags_ & 0x0F];
  put_field(line, &n, command_seq_);
  queue_line(line, n);
}

void Core::queue_status() {
  char line[112];
  uint8_t n = 0;
  line[n++] = 'S';
  put_field(line, &n, kProtocolVersion);
  put_field(line, &n, limits_.steer_min_us);
  put_field(line, &n, limits_.steer_neutral_us);
  put_field(line, &n, limits_.steer_max_us);
  put_field(line, &n, limits_.throttle_min_us);
  put_field(line, &n, limits_.throttle_neutral_us);
  put_field(line, &n, limits_.throttle_max_us);
  put_field(line, &n, limits_.throttle_cap_us);
  put_field(line, &n, limits_.throttle_reversed ? 1 : 0);
  put_field(line, &n, kCommandTimeoutMs);
  put_field(line, &n, kHostTimeoutMs);
  put_field(line, &n, kRcTimeoutMs);
  put_field(line, &n, bad_checksum_);
  put_field(line, &n, bad_format_);
  put_field(line, &n, too_long_);
  put_field(line, &n, repeated_);
  put_field(line, &n, dropped_output_);
  queue_line(line, n);
}

void Core::queue_error(uint32_t now_ms) {
  if (error_due_ == kRejectNone) return;
  if (error_sent_ && !elapsed(now_ms, error_at_ms_, kReportPeriodMs)) return;  // at most one a report period
  static const char* const kReasons[] = {"", "CHECKSUM", "FORMAT", "LONG", "REPEAT"};
  char line[32];
  uint8_t n = 0;
  line[n++] = 'E';
  line[n++] = ',';
  for (const char* r = kReasons[error_due_]; *r; ++r) line[n++] = *r;
  put_field(line, &n, static_cast<uint16_t>(bad_checksum_ + bad_format_ + too_long_ + repeated_));
  queue_line(line, n);
  error_due_ = kRejectNone;
  error_sent_ = true;
  error_at_ms_ = now_ms;
}

}  // namespace bridge
