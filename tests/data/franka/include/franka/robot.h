// Declarations only: the part of libfranka's franka::Robot that momobs-jax's Franka example
// calls (connect, loadModel, the torque control loop), with libfranka's signatures. Not
// libfranka's code; the tests' stub (tests/data/franka/franka_stub.cpp) replays a recorded
// trajectory in control(). The private part is the stub's own. Upstream: include/franka/robot.h
// and lowpass_filter.h (kDefaultCutoffFrequency) of https://github.com/frankarobotics/libfranka
// (read at commits 339ae02c and 6f70f49a), Apache-2.0.
#pragma once

#include <cstddef>
#include <functional>
#include <memory>
#include <string>

#include <franka/control_types.h>
#include <franka/duration.h>
#include <franka/robot_state.h>

namespace franka {

constexpr double kDefaultCutoffFrequency = 100.0;

class Model;

class Robot {
 public:
  explicit Robot(const std::string& franka_address,
                 RealtimeConfig realtime_config = RealtimeConfig::kEnforce,
                 size_t log_size = 50);
  virtual ~Robot() noexcept;

  // The torque control loop: control_callback is called at 1 kHz with the latest state and
  // the time since the previous call (zero on the first call).
  void control(std::function<Torques(const RobotState&, franka::Duration)> control_callback,
               bool limit_rate = false,
               double cutoff_frequency = kDefaultCutoffFrequency);

  Model loadModel();

  Robot(const Robot&) = delete;
  Robot& operator=(const Robot&) = delete;

 private:
  struct Replay;
  std::unique_ptr<Replay> replay_;
};

}  // namespace franka
