// crowdpilot bridge: RC receiver in, steering servo and ESC out, the host on the USB serial port.
// For an ATmega328P at 16 MHz (Arduino Uno, Nano). All logic is in bridge_core.cpp; this file is
// the hardware: pin-change interrupts timing the receiver's pulses, Timer1's hardware PWM making
// the output pulses, the serial port, and the AVR watchdog. Wiring, upload and the protocol:
// docs/robot.md ("The Arduino bridge").
//
//   D2  <- receiver steering       D9  (OC1A) -> steering servo
//   D3  <- receiver throttle       D10 (OC1B) -> ESC
//   D4  <- receiver mode switch    D13        LED: on while the host drives
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "bridge_config.h"
#include "bridge_core.h"

#if !defined(__AVR_ATmega328P__) && !defined(__AVR_ATmega168__)
#error "crowdpilot_bridge is written for an ATmega328P board (Arduino Uno or Nano)"
#endif
#if F_CPU != 16000000L
#error "crowdpilot_bridge times its output pulses for a 16 MHz clock"
#endif

static_assert(bridge::limits_valid(kCarLimits),
              "bridge_config.h: need min < neutral < max within 500..2500 us, and the cap between the "
              "throttle's neutral and its forward limit");

namespace {

const long kBaud = 115200;
const uint8_t kSteerOutPin = 9;      // OC1A
const uint8_t kThrottleOutPin = 10;  // OC1B
const uint8_t kLedPin = 13;
// receiver inputs on port D, in bridge::Channel order: PD2 (D2), PD3 (D3), PD4 (D4), all on PCINT2
const uint8_t kRcBit[bridge::kChannels] = {PD2, PD3, PD4};
const uint16_t kTimer1Top = 39999;  // 20 ms frames at 2 MHz (16 MHz / 8): 0.5 us resolution

bridge::Core core(kCarLimits);

volatile uint16_t g_width_us[bridge::kChannels];
volatile uint8_t g_pulses[bridge::kChannels];  // pulses finished, per channel (wraps)
uint32_t g_rise_us[bridge::kChannels];         // used by the ISR only
volatile uint8_t g_last_pins;
uint8_t g_pulses_seen[bridge::kChannels];
uint16_t g_steer_written_us, g_throttle_written_us;

void write_outputs(uint16_t steer_us, uint16_t throttle_us) {
  // OCR1A/B are double-buffered in fast PWM: a new width starts with the next frame, never mid-pulse
  OCR1A = static_cast<uint16_t>(steer_us * 2 - 1);
  OCR1B = static_cast<uint16_t>(throttle_us * 2 - 1);
  g_steer_written_us = steer_us;
  g_throttle_written_us = throttle_us;
}

void start_pwm() {
  TCCR1A = 0;
  TCCR1B = 0;
  TCNT1 = 0;
  ICR1 = kTimer1Top;
  write_outputs(kCarLimits.steer_neutral_us, kCarLimits.throttle_neutral_us);
  // mode 14 (fast PWM, TOP = ICR1), non-inverting on OC1A and OC1B, prescaler 8
  TCCR1A = _BV(COM1A1) | _BV(COM1B1) | _BV(WGM11);
  TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
  pinMode(kSteerOutPin, OUTPUT);
  pinMode(kThrottleOutPin, OUTPUT);
}

void start_receiver() {
  for (uint8_t c = 0; c < bridge::kChannels; ++c) {
    DDRD &= static_cast<uint8_t>(~_BV(kRcBit[c]));
    PORTD |= _BV(kRcBit[c]);  // pull-up: a loose wire reads a steady high, no edges, so "lost"
  }
  g_last_pins = PIND;
  PCMSK2 |= _BV(PCINT18) | _BV(PCINT19) | _BV(PCINT20);
  PCIFR = _BV(PCIF2);
  PCICR |= _BV(PCIE2);
}

}  // namespace

// The watchdog stays enabled across its own reset: clear it before anything else runs
// (avr-libc's documented pattern), or an old bootloader resets forever.
void clear_watchdog_early() __attribute__((naked, used, section(".init3")));
void clear_watchdog_early() {
  MCUSR = 0;
  wdt_disable();
}

ISR(PCINT2_vect) {
  const uint32_t now_us = micros();
  const uint8_t pins = PIND;
  const uint8_t changed = pins ^ g_last_pins;
  g_last_pins = pins;
  for (uint8_t c = 0; c < bridge::kChannels; ++c) {
    const uint8_t mask = _BV(kRcBit[c]);
    if (!(changed & mask)) continue;
    if (pins & mask) {
      g_rise_us[c] = now_us;
    } else {
      const uint32_t width = now_us - g_rise_us[c];
      g_width_us[c] = width > 0xFFFFu ? 0xFFFFu : static_cast<uint16_t>(width);
      ++g_pulses[c];
    }
  }
}

void setup() {
  start_pwm();  // neutral pulses from the first frame
  pinMode(kLedPin, OUTPUT);
  Serial.begin(kBaud);
  start_receiver();
  core.begin(millis());
  // a loop stuck for 250 ms resets the board: its pins float, the pulses stop, and the ESC's own
  // signal-loss failsafe holds the car until setup() gives neutral again
  wdt_enable(WDTO_250MS);
}

void loop() {
  wdt_reset();
  const uint32_t now_ms = millis();

  for (uint8_t c = 0; c < bridge::kChannels; ++c) {
    noInterrupts();
    const uint8_t pulses = g_pulses[c];
    const uint16_t width = g_width_us[c];
    interrupts();
    if (pulses != g_pulses_seen[c]) {
      g_pulses_seen[c] = pulses;
      core.on_pulse(c, width, now_ms);
    }
  }

  for (uint8_t i = 0; i < 64 && Serial.available() > 0; ++i) {
    core.on_byte(static_cast<uint8_t>(Serial.read()), now_ms);
  }

  core.tick(now_ms);
  if (core.steer_out_us() != g_steer_written_us || core.throttle_out_us() != g_throttle_written_us) {
    write_outputs(core.steer_out_us(), core.throttle_out_us());
  }
  digitalWrite(kLedPin, core.mode() == bridge::kAuto && !(core.flags() & (bridge::kCommandStale | bridge::kHostLost)) ? HIGH : LOW);

  // never block: only what the transmit buffer takes now
  while (core.has_output() && Serial.availableForWrite() > 0) {
    Serial.write(core.output_at(0));
    core.pop_output();
  }
}
