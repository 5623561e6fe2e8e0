// momobs_franka.hpp -- the momentum observer's inputs from libfranka's model (momobs-jax).
//
// The observers of momobs_observer.h need, per sample, the generalised momentum and
//
//   beta = C(q, dq)^T dq - g(q)                                       [N m]
//
// (docs/dynamics.md, eq. 4). libfranka's franka::Model gives mass(state) = M(q) (7x7,
// column-major), coriolis(state) = C(q, dq) dq -- NOT C^T dq -- and gravity(state) = g(q).
// For every C with Mdot = C + C^T (the skew-symmetry property; the Christoffel C has it),
//
//   C^T dq = Mdot dq - C dq,   so   beta = Mdot dq - coriolis - gravity,
//
// and C dq is the one vector of the dynamics that every such C shares. libfranka has no Mdot,
// so this header takes it from the mass matrices of successive samples, at the sample times
// t_k (robot_state.time), h1 = t_k - t_{k-1}, h2 = t_{k-1} - t_{k-2}:
//
//   MdotScheme::kBdf2 (default): the derivative at t_k of the parabola through the last three
//     samples (second-order backward difference; causal, no delay), for any h1, h2 > 0:
//       Mdot_k ~ (2 h1 + h2) / (h1 (h1 + h2)) M_k - (h1 + h2) / (h1 h2) M_{k-1}
//                + h1 / (h2 (h1 + h2)) M_{k-2}
//     = (3 M_k - 4 M_{k-1} + M_{k-2}) / (2 h) at a fixed period h. Error of beta (estimate
//     minus truth): -(h1 (h1 + h2) / 6) M'''(t_k) dq_k + O(h^3), i.e. -(h^2 / 3) M''' dq:
//     SECOND order (halving h divides it by 4).
//   MdotScheme::kBackward: (M_k - M_{k-1}) / h1. Error -(h1 / 2) M''(t_k) dq_k + O(h^2):
//     FIRST order (halving h halves it).
//
// Measured on momobs-jax's arm7 (the Panda's kinematics with Gaz et al. 2019's identified
// inertia) along q = q0 + a (1 - cos 2 pi f t), a = 0.3-0.6 rad, f = 0.5-1.1 Hz, |beta| up to
// 20 N m: the largest beta error over 1 s was 5.5e-5 N m at 1 kHz and 1.4e-5 N m at 2 kHz
// with kBdf2 (ratio 4.0), 1.3e-2 and 6.5e-3 N m with kBackward (ratio 2.0)
// (tests/export/test_franka_beta.py). Noise: if M(q) carries independent noise of std s per
// sample (from encoder noise), the estimate carries s sqrt(a0^2 + a1^2 + a2^2): 2.55 s / h
// for kBdf2, 1.41 s / h for kBackward at a fixed period.
//
// The first sample(s): beta needs one previous mass matrix (kBackward) or two (kBdf2); until
// then update() returns kWarmingUp and beta() is NaN (p() is valid), so a caller that ignores
// the status is refused by momobs_step_d (MOMOBS_ERR_INPUT) rather than fed a wrong beta. Start
// the observer at the first sample that returns kOk (momobs_step_d then takes p there as p_0).
// A step longer than max_step (default 10 ms: a pause, a restarted control loop) starts the
// history again at that sample; a time that does not increase, or a NaN/inf input, is refused
// (kBadTime, kNonFinite: beta() and p() NaN, the history as it was). Lost packets (a 2 ms step
// at 1 kHz) are handled by the unequal-step formula.
//
// Time: seconds, strictly increasing; from libfranka pass robot_state.time.toSec() (a
// franka::Duration of millisecond resolution, so at 1 kHz the step is exactly 1 ms up to the
// rounding of the two times, ~1e-13 s after hours).
//
// Units: M in kg m^2, coriolis and gravity in N m, dq in rad/s, time in s; beta and Mdot dq
// in N m, p = M dq in N m s.
//
// C++17, header-only, the standard library's <array> and <cmath> only (no libfranka, no
// allocation, no exceptions: safe in a 1 kHz callback). The libfranka-shaped overload
// update(model, state) is a template, so this header compiles without libfranka.
//
//   momobs::FrankaBeta inputs;                                    // one per control loop
//   each sample:  if (inputs.update(model, state) == momobs::FrankaBetaStatus::kOk)
//                   momobs_step_d(&obs, state.tau_J.data(), inputs.beta().data(),
//                                 inputs.p().data(), state.dq.data(), tau_ext, flags);
//
// See momobs_jax/export/c/franka_example.cpp and docs/export.md ("beta on a Franka").
#ifndef MOMOBS_FRANKA_HPP
#define MOMOBS_FRANKA_HPP

#include <array>
#include <cmath>

namespace momobs {

// How Mdot is taken from successive mass matrices (the value is the order of the error).
enum class MdotScheme { kBackward = 1, kBdf2 = 2 };

// What one update() did.
enum class FrankaBetaStatus {
  kOk = 0,          // beta(), p() and mdot_dq() hold this sample's values
  kWarmingUp = 1,   // accepted, p() valid, beta() NaN: not enough history yet
  kBadTime = -1,    // refused: time not greater than the previous sample's
  kNonFinite = -2,  // refused: an input (or the time) is NaN or infinite
};

class FrankaBeta {
 public:
  static constexpr int kJoints = 7;
  using Vector = std::array<double, 7>;
  using Matrix = std::array<double, 49>;  // column-major: M(i, j) = m[i + 7 j], as libfranka

  // scheme: kBdf2 (second order, default) or kBackward (first order).
  // max_step: the longest step (s) still differenced; a longer one restarts the history.
  //   One that is not > 0 (or NaN) makes every sample a restart: beta is never valid.
  explicit FrankaBeta(MdotScheme scheme = MdotScheme::kBdf2, double max_step = 0.01) noexcept
      : scheme_(scheme), max_step_(max_step) {
    reset();
  }

  // Forget the history: the next sample is the first (call it when a control loop starts).
  void reset() noexcept {
    count_ = 0;
    status_ = FrankaBetaStatus::kWarmingUp;
    beta_.fill(nan());
    p_.fill(nan());
    mdot_dq_.fill(nan());
  }

  // One sample: mass = M(q_k) (column-major), coriolis = C(q_k, dq_k) dq_k, gravity = g(q_k),
  // dq = dq_k, time = t_k in s. Returns the status; see the top of this file.
  FrankaBetaStatus update(const Matrix& mass, const Vector& coriolis, const Vector& gravity,
                          const Vector& dq, double time) noexcept {
    bool finite = std::isfinite(time);
    for (int i = 0; i < 49; ++i) finite = finite && std::isfinite(mass[i]);
    for (int i = 0; i < kJoints; ++i)
      finite = finite && std::isfinite(coriolis[i]) && std::isfinite(gravity[i]) &&
               std::isfinite(dq[i]);
    if (!finite) return refuse(FrankaBetaStatus::kNonFinite);
    if (count_ > 0 && !(time > time_[0])) return refuse(FrankaBetaStatus::kBadTime);
    if (count_ > 0 && !(time - time_[0] <= max_step_)) count_ = 0;  // a gap: start again

    for (int i = 0; i < kJoints; ++i) {  // p = M dq
      double s = 0.0;
      for (int j = 0; j < kJoints; ++j) s += mass[i + kJoints * j] * dq[j];
      p_[i] = s;
    }
    const int needed = scheme_ == MdotScheme::kBackward ? 1 : 2;
    if (count_ >= needed) {
      double a0, a1, a2 = 0.0;  // Mdot_k ~ a0 M_k + a1 M_{k-1} + a2 M_{k-2}
      const double h1 = time - time_[0];
      if (scheme_ == MdotScheme::kBackward) {
        a0 = 1.0 / h1;
        a1 = -a0;
      } else {
        const double h2 = time_[0] - time_[1];
        a0 = (2.0 * h1 + h2) / (h1 * (h1 + h2));
        a1 = -(h1 + h2) / (h1 * h2);
        a2 = h1 / (h2 * (h1 + h2));
      }
      for (int i = 0; i < kJoints; ++i) {
        double s = 0.0;
        for (int j = 0; j < kJoints; ++j) {
          const int ij = i + kJoints * j;
          s += ((a0 * mass[ij] + a1 * mass_[0][ij]) + a2 * mass_[1][ij]) * dq[j];
        }
        mdot_dq_[i] = s;
        beta_[i] = (s - coriolis[i]) - gravity[i];  // C^T dq - g = Mdot dq - C dq - g
      }
      status_ = FrankaBetaStatus::kOk;
    } else {
      beta_.fill(nan());
      mdot_dq_.fill(nan());
      status_ = FrankaBetaStatus::kWarmingUp;
    }
    mass_[1] = mass_[0];
    mass_[0] = mass;
    time_[1] = time_[0];
    time_[0] = time;
    if (count_ < 2) ++count_;
    return status_;
  }

  // The same from libfranka: model.mass(state), model.coriolis(state), model.gravity(state),
  // state.dq and state.time.toSec() (any types with those members: no libfranka include).
  template <class Model, class State>
  FrankaBetaStatus update(const Model& model, const State& state) noexcept {
    return update(model.mass(state), model.coriolis(state), model.gravity(state), state.dq,
                  state.time.toSec());
  }

  const Vector& beta() const noexcept { return beta_; }        // C^T dq - g [N m]
  const Vector& p() const noexcept { return p_; }              // M dq [N m s]
  const Vector& mdot_dq() const noexcept { return mdot_dq_; }  // Mdot dq [N m]
  FrankaBetaStatus status() const noexcept { return status_; }
  MdotScheme scheme() const noexcept { return scheme_; }

 private:
  static double nan() noexcept { return std::nan(""); }

  FrankaBetaStatus refuse(FrankaBetaStatus why) noexcept {
    beta_.fill(nan());
    p_.fill(nan());
    mdot_dq_.fill(nan());
    status_ = why;
    return why;
  }

  MdotScheme scheme_;
  double max_step_;
  int count_ = 0;                      // how many previous samples the history holds (<= 2)
  std::array<Matrix, 2> mass_{};       // M_{k-1}, M_{k-2}
  std::array<double, 2> time_{};       // t_{k-1}, t_{k-2}
  Vector beta_{}, p_{}, mdot_dq_{};
  FrankaBetaStatus status_ = FrankaBetaStatus::kWarmingUp;
};

}  // namespace momobs

#endif  // MOMOBS_FRANKA_HPP
