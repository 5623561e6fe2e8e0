// The tests' stand-in for libfranka (tests/export/test_franka_beta.py): definitions of the
// declarations in tests/data/franka/include/franka/*.h that replay a recorded trajectory of
// momobs-jax's arm7 instead of talking to a robot. Written for these tests; no libfranka code.
//
//   franka::Robot robot(PATH)   reads PATH: rows of 85 doubles (native byte order):
//                               time [ms], q[7], dq[7], tau_J[7], mass[49] (column-major),
//                               coriolis[7] (= C(q, dq) dq), gravity[7]
//   robot.control(callback)     calls callback(state, period) once per row (period zero on
//                               the first call, as libfranka), until it returns
//                               MotionFinished(...) or the rows run out; the commanded
//                               torques are checked finite and otherwise ignored (replay)
//   robot.loadModel()           a Model whose mass/coriolis/gravity(state) return the row of
//                               state.time; a state whose q or dq is not that row's aborts
//                               (the example must pass the state it was given)
#include <franka/model.h>
#include <franka/robot.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <stdexcept>
#include <vector>

namespace {

constexpr int kRow = 85;

struct Row {
  double v[kRow];
  std::uint64_t ms() const { return static_cast<std::uint64_t>(v[0]); }
  const double* q() const { return v + 1; }
  const double* dq() const { return v + 8; }
  const double* tau_J() const { return v + 15; }
  const double* mass() const { return v + 22; }
  const double* coriolis() const { return v + 71; }
  const double* gravity() const { return v + 78; }
};

template <std::size_t N>
std::array<double, N> array_of(const double* x) {
  std::array<double, N> out{};
  for (std::size_t i = 0; i < N; ++i) out[i] = x[i];
  return out;
}

}  // namespace

namespace franka {

Duration::Duration() noexcept : duration_(0) {}
Duration::Duration(uint64_t milliseconds) noexcept : duration_(milliseconds) {}
double Duration::toSec() const noexcept { return static_cast<double>(duration_.count()) / 1e3; }
uint64_t Duration::toMSec() const noexcept { return duration_.count(); }
Duration Duration::operator-(const Duration& rhs) const noexcept {
  return Duration(duration_.count() - rhs.duration_.count());
}

Torques::Torques(const std::array<double, 7>& torques) noexcept : tau_J(torques) {}

Torques MotionFinished(Torques command) noexcept {
  command.motion_finished = true;
  return command;
}

struct Robot::Replay {
  std::vector<Row> rows;
};

struct Model::Table {
  const std::vector<Row>* rows;

  const Row& at(const RobotState& state, const char* what) const {
    const std::uint64_t t0 = rows->front().ms(), ms = state.time.toMSec();
    if (ms < t0 || ms - t0 >= rows->size()) {
      std::fprintf(stderr, "stub Model::%s: no sample at %llu ms\n", what,
                   static_cast<unsigned long long>(ms));
      std::abort();
    }
    const Row& row = (*rows)[ms - t0];
    if (std::memcmp(row.q(), state.q.data(), sizeof(double) * 7) != 0 ||
        std::memcmp(row.dq(), state.dq.data(), sizeof(double) * 7) != 0) {
      std::fprintf(stderr, "stub Model::%s: the state is not the one recorded at %llu ms\n",
                   what, static_cast<unsigned long long>(ms));
      std::abort();
    }
    return row;
  }
};

Robot::Robot(const std::string& franka_address, RealtimeConfig, size_t)
    : replay_(new Replay) {
  std::ifstream in(franka_address, std::ios::binary);
  if (!in) throw std::runtime_error("stub Robot: cannot open " + franka_address);
  Row row;
  while (in.read(reinterpret_cast<char*>(row.v), sizeof row.v)) replay_->rows.push_back(row);
  if (replay_->rows.empty()) throw std::runtime_error("stub Robot: no rows in " + franka_address);
}

Robot::~Robot() noexcept = default;

Model Robot::loadModel() {
  std::unique_ptr<Model::Table> table(new Model::Table{&replay_->rows});
  return Model(std::move(table));
}

void Robot::control(std::function<Torques(const RobotState&, franka::Duration)> control_callback,
                    bool, double) {
  Duration previous;
  for (std::size_t k = 0; k < replay_->rows.size(); ++k) {
    const Row& row = replay_->rows[k];
    RobotState state;
    state.q = array_of<7>(row.q());
    state.dq = array_of<7>(row.dq());
    state.tau_J = array_of<7>(row.tau_J());
    state.time = Duration(row.ms());
    const Duration period = k == 0 ? Duration() : state.time - previous;
    previous = state.time;
    const Torques command = control_callback(state, period);
    for (double t : command.tau_J)
      if (!std::isfinite(t)) throw std::invalid_argument("stub Robot: non-finite torque");
    if (command.motion_finished) return;
  }
}

Model::Model(std::unique_ptr<Table> table) noexcept : table_(std::move(table)) {}
Model::Model(Model&& model) noexcept = default;
Model& Model::operator=(Model&& model) noexcept = default;
Model::~Model() noexcept = default;

std::array<double, 49> Model::mass(const RobotState& state) const noexcept {
  return array_of<49>(table_->at(state, "mass").mass());
}

std::array<double, 7> Model::coriolis(const RobotState& state) const noexcept {
  return array_of<7>(table_->at(state, "coriolis").coriolis());
}

std::array<double, 7> Model::gravity(const RobotState& state,
                                     const std::array<double, 3>& gravity_earth) const noexcept {
  if (gravity_earth[0] != 0.0 || gravity_earth[1] != 0.0 || gravity_earth[2] != -9.81) {
    std::fprintf(stderr, "stub Model::gravity: recorded for gravity (0, 0, -9.81) only\n");
    std::abort();
  }
  return gravity(state);
}

std::array<double, 7> Model::gravity(const RobotState& state) const noexcept {
  return array_of<7>(table_->at(state, "gravity").gravity());
}

}  // namespace franka
