// The tests' driver of momobs_franka.hpp alone (tests/export/test_franka_beta.py), at any
// sample rate (libfranka's RobotState::time has millisecond resolution, so rates above 1 kHz
// cannot go through the example program).
//
//   beta_replay bdf2|backward INPUT OUTPUT
// INPUT: rows of 71 doubles (native byte order): time [s], mass[49] (column-major),
//        coriolis[7], gravity[7], dq[7].
// OUTPUT: one row of 1 + 3 x 7 doubles per input row: status (FrankaBetaStatus), beta[7],
//         p[7], mdot_dq[7] (NaN where the status says they are not valid).
#include "momobs_franka.hpp"

#include <cstdio>
#include <cstring>

int main(int argc, char** argv) {
  if (argc != 4 || (std::strcmp(argv[1], "bdf2") != 0 && std::strcmp(argv[1], "backward") != 0)) {
    std::fprintf(stderr, "usage: %s bdf2|backward INPUT OUTPUT\n", argv[0]);
    return 2;
  }
  const momobs::MdotScheme scheme = std::strcmp(argv[1], "bdf2") == 0
                                        ? momobs::MdotScheme::kBdf2
                                        : momobs::MdotScheme::kBackward;
  std::FILE* in = std::fopen(argv[2], "rb");
  std::FILE* out = std::fopen(argv[3], "wb");
  if (!in || !out) {
    std::fprintf(stderr, "cannot open %s or %s\n", argv[2], argv[3]);
    return 1;
  }
  momobs::FrankaBeta inputs(scheme);
  double row[71];
  while (std::fread(row, sizeof row[0], 71, in) == 71) {
    momobs::FrankaBeta::Matrix mass;
    momobs::FrankaBeta::Vector coriolis, gravity, dq;
    for (int i = 0; i < 49; ++i) mass[i] = row[1 + i];
    for (int j = 0; j < 7; ++j) {
      coriolis[j] = row[50 + j];
      gravity[j] = row[57 + j];
      dq[j] = row[64 + j];
    }
    double result[22];
    result[0] = static_cast<double>(inputs.update(mass, coriolis, gravity, dq, row[0]));
    for (int j = 0; j < 7; ++j) {
      result[1 + j] = inputs.beta()[j];
      result[8 + j] = inputs.p()[j];
      result[15 + j] = inputs.mdot_dq()[j];
    }
    std::fwrite(result, sizeof result[0], 22, out);
  }
  std::fclose(in);
  return std::fclose(out) == 0 ? 0 : 1;
}
