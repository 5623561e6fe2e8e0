// Declarations only: libfranka's franka::Torques and MotionFinished(Torques), as the Franka
// example of momobs-jax uses them. Not libfranka's code (upstream defines MotionFinished inline;
// here it is declared and the tests' stub, tests/data/franka/franka_stub.cpp, defines it).
// Upstream: include/franka/control_types.h of https://github.com/frankarobotics/libfranka
// (read at commit 55cad2f3), Apache-2.0.
#pragma once

#include <array>

namespace franka {

enum class RealtimeConfig { kEnforce, kIgnore };

struct Finishable {
  bool motion_finished = false;
};

// Joint torque commands without gravity and friction [N m].
class Torques : public Finishable {
 public:
  Torques(const std::array<double, 7>& torques) noexcept;  // NOLINT: implicit, as upstream
  std::array<double, 7> tau_J{};                            // NOLINT
};

Torques MotionFinished(Torques command) noexcept;

}  // namespace franka
