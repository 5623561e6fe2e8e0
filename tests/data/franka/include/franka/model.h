// Declarations only: the part of libfranka's franka::Model that momobs-jax's Franka example
// calls, with libfranka's signatures (the one-argument overloads that take the load from the
// RobotState). Not libfranka's code; the definitions are the tests' stub
// (tests/data/franka/franka_stub.cpp), which returns arm7's numbers. The private part is the
// stub's own (upstream holds the model library there); user code cannot see the difference.
// Upstream: include/franka/model.h of https://github.com/frankarobotics/libfranka (read at
// commit 6c3d3b7b; also frankaemika/libfranka c452ba20), Apache-2.0. Older libfranka releases
// declared gravity(state, gravity_earth = {{0., 0., -9.81}}) as one overload: the example's
// call gravity(state) compiles against both.
#pragma once

#include <array>
#include <memory>

#include <franka/robot.h>
#include <franka/robot_state.h>

namespace franka {

class Model {
 public:
  Model(Model&& model) noexcept;
  Model& operator=(Model&& model) noexcept;
  ~Model() noexcept;

  // 7x7 mass matrix M(q), column-major [kg m^2]
  std::array<double, 49> mass(const franka::RobotState& robot_state) const noexcept;
  // Coriolis force vector c = C(q, dq) dq [N m] (NOT C^T dq)
  std::array<double, 7> coriolis(const franka::RobotState& robot_state) const noexcept;
  // gravity vector g(q) [N m]
  std::array<double, 7> gravity(const franka::RobotState& robot_state,
                                const std::array<double, 3>& gravity_earth) const noexcept;
  std::array<double, 7> gravity(const franka::RobotState& robot_state) const noexcept;

  Model(const Model&) = delete;
  Model& operator=(const Model&) = delete;

 private:
  friend class Robot;
  struct Table;
  explicit Model(std::unique_ptr<Table> table) noexcept;
  std::unique_ptr<Table> table_;
};

}  // namespace franka
