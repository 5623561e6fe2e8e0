// franka_example.cpp -- a momentum observer in a libfranka torque control loop (momobs-jax).
//
// What a user writes: each sample, libfranka's Model gives M(q), C(q, dq) dq and g(q) for
// the RobotState; momobs_franka.hpp turns them into the observer's inputs p = M dq and
// beta = C^T dq - g = Mdot dq - C dq - g (Mdot from successive mass matrices, second order);
// the C runtime (momobs_observer.h) steps the observer with the known torque tau = tau_J,
// the link-side joint torque sensors (gravity included, motor friction not), and returns the
// external torque estimate and the joints over their thresholds. The loop commands zero
// torque (the robot compensates gravity itself): push the arm by hand and watch tau_ext.
// docs/export.md, "beta on a Franka (libfranka)".
//
// Build, with libfranka installed and the observer's constants exported for 1 kHz:
//   momobs export gains.json --to c --dt 0.001 --thresholds 3 --out momobs_gains.h
//   g++ -std=c++17 -O2 -Wall -Wextra -ffp-contract=off -I . -I MOMOBS_C_DIR
//       franka_example.cpp -o franka_example -lfranka
// (one command; MOMOBS_C_DIR: momobs_jax/export/c of the installed package, which holds
// momobs_observer.h and momobs_franka.hpp)
// Run (the robot's FCI enabled, brakes open, user stop in reach):
//   ./franka_example <robot-hostname> <seconds> <log-file>
// The log (written after the loop, nothing is written inside it): one row of 30 doubles per
// sample, native byte order: time [s], status (0: the observer stepped; 1: warming up; < 0:
// refused, see the code), beta[7] [N m], p[7] [N m s], tau_ext[7] [N m], flags[7] (0 or 1).
//
// Assumed: the load on the flange is configured (Desk or Robot::setLoad), so that M, C dq and
// g include it (an unconfigured load is an external torque to the observer); sensor offsets of
// tau_J show as a constant tau_ext. The observer's step covers the configured dt (1 ms): a
// lost packet (a 2 ms step) costs the observer one sample of integration, beta's difference
// quotient takes the real step. The tests compile this file with -Werror against declarations
// of the libfranka calls it makes and run it on a replayed arm7 trajectory
// (tests/export/test_franka_beta.py).
#define MOMOBS_IMPLEMENTATION
#include "momobs_gains.h"  // from `momobs export --to c`; includes momobs_observer.h
#include "momobs_franka.hpp"

#include <franka/model.h>
#include <franka/robot.h>

#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <vector>

#if MOMOBS_GAINS_N != 7
#error "the Franka has 7 joints: export gains for 7"
#endif

namespace {

// One sample of the log: 30 doubles.
struct Record {
  double time, status;
  std::array<double, 7> beta, p, tau_ext, flags;
};

// The observer and its inputs, one per control loop.
class FrankaObserver {
 public:
  // 0, or the runtime's error code for a rejected configuration.
  int init() {
    momobs_config_d cfg;
    momobs_gains_config_d(&cfg);
    return momobs_init_d(&obs_, &cfg);
  }

  // One sample: tau_ext and flags are this sample's estimate (zero while warming up).
  // Returns 0 when the observer stepped, 1 while beta warms up (the first two samples), a
  // FrankaBetaStatus < 0 for a state it refused, or the runtime's code (<= -9) for a sample
  // the observer refused; a refused sample leaves both as they were.
  int sample(const franka::Model& model, const franka::RobotState& state,
             std::array<double, 7>& tau_ext, std::array<int, 7>& flags) noexcept {
    const momobs::FrankaBetaStatus status = inputs_.update(model, state);
    if (status != momobs::FrankaBetaStatus::kOk) {
      tau_ext.fill(0.0);
      flags.fill(0);
      return static_cast<int>(status);
    }
    const int rc = momobs_step_d(&obs_, state.tau_J.data(), inputs_.beta().data(),
                                 inputs_.p().data(), state.dq.data(), tau_ext.data(),
                                 flags.data());
    return rc < 0 ? rc : 0;
  }

  const momobs::FrankaBeta& inputs() const noexcept { return inputs_; }

 private:
  momobs_d obs_{};
  momobs::FrankaBeta inputs_{momobs::MdotScheme::kBdf2};
};

int write_log(const char* path, const std::vector<Record>& log) {
  std::FILE* out = std::fopen(path, "wb");
  if (!out) {
    std::fprintf(stderr, "cannot write %s\n", path);
    return 1;
  }
  for (const Record& r : log) {
    double row[30];
    row[0] = r.time;
    row[1] = r.status;
    for (int j = 0; j < 7; ++j) {
      row[2 + j] = r.beta[j];
      row[9 + j] = r.p[j];
      row[16 + j] = r.tau_ext[j];
      row[23 + j] = r.flags[j];
    }
    std::fwrite(row, sizeof row[0], 30, out);
  }
  return std::fclose(out) == 0 ? 0 : 1;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 4) {
    std::fprintf(stderr, "usage: %s ROBOT_HOSTNAME SECONDS LOG_FILE\n", argv[0]);
    return 2;
  }
  const double seconds = std::atof(argv[2]);
  if (!(seconds > 0.0 && seconds < 3600.0)) {
    std::fprintf(stderr, "SECONDS must be in (0, 3600), got %s\n", argv[2]);
    return 2;
  }
  FrankaObserver observer;
  const int rc = observer.init();
  if (rc != MOMOBS_OK) {
    std::fprintf(stderr, "momobs_init_d: %s\n", momobs_status_string(rc));
    return 1;
  }
  std::vector<Record> log;
  log.reserve(static_cast<std::size_t>(seconds * 1000.0) + 16);  // no allocation in the loop
  long flagged = 0, refused = 0;
  try {
    franka::Robot robot(argv[1]);
    franka::Model model = robot.loadModel();
    double time = 0.0;
    const std::array<double, 7> zero{};
    robot.control([&](const franka::RobotState& state, franka::Duration period) -> franka::Torques {
      time += period.toSec();  // zero on the first call
      Record r;
      std::array<int, 7> flags{};
      const int status = observer.sample(model, state, r.tau_ext, flags);
      r.time = state.time.toSec();
      r.status = status;
      r.beta = observer.inputs().beta();
      r.p = observer.inputs().p();
      for (int j = 0; j < 7; ++j) {
        r.flags[j] = flags[j];
        flagged += flags[j] != 0;
      }
      refused += status < 0;
      if (log.size() < log.capacity()) log.push_back(r);
      // ... a controller would go here; zero torque leaves the robot in gravity compensation
      const franka::Torques command(zero);
      return time >= seconds ? franka::MotionFinished(command) : command;
    });
  } catch (const std::exception& e) {
    std::fprintf(stderr, "%s\n", e.what());
    write_log(argv[3], log);
    return 1;
  }
  std::printf("%zu samples, %ld refused, %ld joint flags\n", log.size(), refused, flagged);
  return write_log(argv[3], log);
}
