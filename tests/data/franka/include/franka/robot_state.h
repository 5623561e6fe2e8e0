// Declarations only: the fields of libfranka's franka::RobotState that momobs-jax's Franka
// example reads (the real struct has many more), with libfranka's names and types. Not
// libfranka's code. Upstream: include/franka/robot_state.h of
// https://github.com/frankarobotics/libfranka (read at commit 306208c4), Apache-2.0.
#pragma once

#include <array>

#include <franka/duration.h>

namespace franka {

struct RobotState {
  std::array<double, 7> tau_J{};  // measured link-side joint torque [N m]  // NOLINT
  std::array<double, 7> q{};      // measured joint position [rad]
  std::array<double, 7> dq{};     // measured joint velocity [rad/s]
  Duration time{};                // strictly increasing time since robot start (ms resolution)
};

}  // namespace franka
