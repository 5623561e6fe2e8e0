// Declarations only: the part of libfranka's franka::Duration that momobs-jax's Franka example
// uses, with libfranka's signatures, so that the example compiles in the tests without
// libfranka. Not libfranka's code; the definitions are the tests' stub
// (tests/data/franka/franka_stub.cpp). Upstream: include/franka/duration.h of
// https://github.com/frankaemika/libfranka (read at commit 0b79e4a1), Apache-2.0.
#pragma once

#include <chrono>
#include <cstdint>

namespace franka {

// A duration of millisecond resolution (RobotState::time, the control callback's period).
class Duration {
 public:
  Duration() noexcept;
  explicit Duration(uint64_t milliseconds) noexcept;
  double toSec() const noexcept;
  uint64_t toMSec() const noexcept;
  Duration operator-(const Duration& rhs) const noexcept;

 private:
  std::chrono::duration<uint64_t, std::milli> duration_;
};

}  // namespace franka
