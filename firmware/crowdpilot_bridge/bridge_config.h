// The car's pulse limits, compiled into the bridge. Keep them equal to the car config's
// [steering] and [throttle] tables and cap_us (docs/robot.md): the host driver reads them back on
// connect and refuses a board whose limits differ, naming both.
#ifndef CROWDPILOT_BRIDGE_CONFIG_H
#define CROWDPILOT_BRIDGE_CONFIG_H

#include "bridge_core.h"

constexpr bridge::Limits kCarLimits = {
    1000, 1500, 2000,  // steering: min_us, neutral_us, max_us
    1000, 1500, 2000,  // throttle: min_us, neutral_us, max_us
    1750,              // cap_us: the throttle never passes it (the paper's cap)
    false,             // throttle reversed (the cap is then below neutral)
};

#endif  // CROWDPILOT_BRIDGE_CONFIG_H
