// Fused CPU kernels of one Kalman filter step and one IMM step (registered as operators by ops.cpp).
//
// The same equations as estimators/kalman.py and estimators/imm.py (those are the reference
// and the tests compare the two), written for speed: each block of tracks is loaded into SIMD
// vectors, one lane per track, and the whole step (prediction, every sequential update, the
// outputs) runs on those vectors without touching memory in between. The zeros of F are
// skipped at compile time (a bit pattern per motion model), H = [I4 0] is a selection, and
// covariances are symmetric by construction (upper triangle computed, mirrored).
//
// Lanes whose float32 posterior is not Cholesky-factorable are recomputed in float64 and cast
// back, as the torch path's float64 fallback does. Threads split the blocks.

#include "kernels.h"
#include "simd.h"

namespace {


// Nonzero pattern of F, bit 6*i + k set where F[i][k] may be nonzero (state x, y, vx, vy, ax, ay).
constexpr uint64_t bit(int i, int k) { return uint64_t(1) << (6 * i + k); }
constexpr uint64_t kPatternCV = bit(0, 0) | bit(0, 2) | bit(1, 1) | bit(1, 3) | bit(2, 2) | bit(3, 3);
constexpr uint64_t kPatternCA = kPatternCV | bit(0, 4) | bit(1, 5) | bit(2, 4) | bit(3, 5) | bit(4, 4) | bit(5, 5);
constexpr uint64_t kPatternCT = bit(0, 0) | bit(0, 2) | bit(0, 3) | bit(1, 1) | bit(1, 2) | bit(1, 3) | bit(2, 2) |
                                bit(2, 3) | bit(3, 2) | bit(3, 3) | bit(4, 2) | bit(4, 3) | bit(5, 2) | bit(5, 3);

}  // namespace


namespace {

template <typename V> struct Gaussian {
  V x[6];
  V P[6][6];
};

template <typename V, typename IO> inline void load_gaussian(const IO* xs, const IO* Ps, int64_t slot, int64_t slots, Block b, Gaussian<V>& g) {
  for (int i = 0; i < 6; ++i) g.x[i] = load<V>(xs, 6 * slots, 6 * slot + i, b);
  for (int i = 0; i < 6; ++i)
    for (int j = 0; j < 6; ++j) g.P[i][j] = load<V>(Ps, 36 * slots, 36 * slot + 6 * i + j, b);
}
template <typename V, typename IO> inline void store_gaussian(IO* xs, IO* Ps, int64_t slot, int64_t slots, Block b, const Gaussian<V>& g) {
  for (int i = 0; i < 6; ++i) store(xs, 6 * slots, 6 * slot + i, b, g.x[i]);
  for (int i = 0; i < 6; ++i)
    for (int j = 0; j < 6; ++j) store(Ps, 36 * slots, 36 * slot + 6 * i + j, b, g.P[i][j]);
}

// x = F x, P = F P F^T + Q, with Q = var * Gamma Gamma^T per axis, Gamma = [dt^2/2, dt, 1].
template <uint64_t Pattern, typename V> inline void predict_with(const V F[6][6], V variance, V dt, Gaussian<V>& g) {
  V FP[6][6], x[6];
#pragma GCC unroll 6
  for (int i = 0; i < 6; ++i) {
    x[i] = V{};
#pragma GCC unroll 6
    for (int k = 0; k < 6; ++k)
      if (Pattern & bit(i, k)) x[i] += F[i][k] * g.x[k];
#pragma GCC unroll 6
    for (int j = 0; j < 6; ++j) {
      FP[i][j] = V{};
#pragma GCC unroll 6
      for (int k = 0; k < 6; ++k)
        if (Pattern & bit(i, k)) FP[i][j] += F[i][k] * g.P[k][j];
    }
  }
  const V gamma[3] = {splat<V>(0.5) * dt * dt, dt, splat<V>(1)};
#pragma GCC unroll 6
  for (int i = 0; i < 6; ++i) {
    g.x[i] = x[i];
#pragma GCC unroll 6
    for (int j = i; j < 6; ++j) {
      V total = (i % 2 == j % 2) ? variance * gamma[i / 2] * gamma[j / 2] : V{};
#pragma GCC unroll 6
      for (int k = 0; k < 6; ++k)
        if (Pattern & bit(j, k)) total += FP[i][k] * F[j][k];
      g.P[i][j] = g.P[j][i] = total;
    }
  }
}

template <typename V> inline void predict(const KbModel& model, V dt, Gaussian<V>& g) {
  using S = Scalar<V>;
  V F[6][6] = {};
  const V one = splat<V>(1), variance = splat<V>(model.noise_variance);
  if (model.kind == kConstantTurn) {
    const S w = S(model.turn_rate);
    V sin, cos, sin_over_w, one_minus_cos_over_w;
    for (int l = 0; l < width<V>(); ++l) {
      const S angle = w * dt[l];
      sin[l] = std::sin(angle);
      cos[l] = std::cos(angle);
      // (1 - cos wT)/w = 2 sin^2(wT/2)/w: no cancellation for small wT; w = 0 is the limit.
      sin_over_w[l] = w == 0 ? dt[l] : sin[l] / w;
      one_minus_cos_over_w[l] = w == 0 ? S(0) : 2 * std::sin(S(0.5) * angle) * std::sin(S(0.5) * angle) / w;
    }
    F[0][0] = F[1][1] = one;
    F[0][2] = F[1][3] = sin_over_w;
    F[0][3] = -one_minus_cos_over_w;
    F[1][2] = one_minus_cos_over_w;
    F[2][2] = F[3][3] = cos;
    F[2][3] = -sin;
    F[3][2] = sin;
    F[4][2] = -w * sin;
    F[4][3] = -w * cos;
    F[5][2] = w * cos;
    F[5][3] = -w * sin;
    predict_with<kPatternCT>(F, variance, dt, g);
    return;
  }
  F[0][0] = F[1][1] = F[2][2] = F[3][3] = one;
  F[0][2] = F[1][3] = dt;
  if (model.kind == kConstantAcceleration) {
    F[0][4] = F[1][5] = S(0.5) * dt * dt;
    F[2][4] = F[3][5] = dt;
    F[4][4] = F[5][5] = one;
    predict_with<kPatternCA>(F, variance, dt, g);
  } else {
    predict_with<kPatternCV>(F, variance, dt, g);
  }
}

template <typename V> struct Innovation {
  V residual[4];
  V covariance[4][4];
  V log_likelihood;
};

// One sequential update with one 4-D point where `valid` (Joseph form, Cholesky solves).
template <typename V, typename M> inline void update(Gaussian<V>& g, const V z[4], const V R_in[4][4], M valid, Innovation<V>& out) {
  V R[4][4], L[4][4] = {}, K[6][4];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      // Padding may hold any R: the identity keeps everything finite, as in the torch path.
      R[i][j] = valid ? R_in[i][j] : splat<V>(i == j);
      out.covariance[i][j] = g.P[i][j] + R[i][j];
    }
  V inverse_diagonal[4];  // multiplications instead of 4 x 13 divisions in the solves
  cholesky<4>(out.covariance, L, inverse_diagonal);
  // Row i of K = P H^T S^-1 solves S k = P[i][0:4].
  for (int i = 0; i < 6; ++i) {
    V y[4];
    for (int a = 0; a < 4; ++a) {
      V total = g.P[i][a];
      for (int k = 0; k < a; ++k) total -= L[a][k] * y[k];
      y[a] = total * inverse_diagonal[a];
    }
    for (int a = 3; a >= 0; --a) {
      V total = y[a];
      for (int k = a + 1; k < 4; ++k) total -= L[k][a] * K[i][k];
      K[i][a] = total * inverse_diagonal[a];
    }
  }
  V residual[4];
  for (int a = 0; a < 4; ++a) residual[a] = z[a] - g.x[a];
  out.log_likelihood = valid ? log_likelihood4(L, inverse_diagonal, residual) : V{};
  // (I - KH) P (I - KH)^T + K R K^T, with A = I - KH differing from I in its first 4 columns.
  V AP[6][6], KR[6][4];
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j < 6; ++j) {
      V total = g.P[i][j];
      for (int m = 0; m < 4; ++m) total -= K[i][m] * g.P[m][j];
      AP[i][j] = total;
    }
    for (int n = 0; n < 4; ++n) {
      V total = V{};
      for (int m = 0; m < 4; ++m) total += K[i][m] * R[m][n];
      KR[i][n] = total;
    }
  }
  for (int i = 0; i < 4; ++i) out.residual[i] = valid ? residual[i] : V{};
  for (int i = 0; i < 6; ++i) {
    V x = g.x[i];
    for (int m = 0; m < 4; ++m) x += K[i][m] * residual[m];
    g.x[i] = valid ? x : g.x[i];
  }
  for (int i = 0; i < 6; ++i)
    for (int j = i; j < 6; ++j) {
      V total = AP[i][j];
      for (int m = 0; m < 4; ++m) total += KR[i][m] * K[j][m] - AP[i][m] * K[j][m];
      g.P[i][j] = g.P[j][i] = valid ? total : g.P[i][j];
    }
}

// The lanes whose covariance is Cholesky-factorable.
template <typename V> inline auto factorable(const V P[6][6]) {
  V L[6][6] = {}, inverse_diagonal[6];
  return cholesky<6>(P, L, inverse_diagonal);
}

// Lane bits (of the block's real lanes) where `ok` is false.
template <typename M> inline uint32_t failing_lanes(M ok, Block b) {
  uint32_t bad = 0;
  for (int l = 0; l < b.count; ++l) bad |= ok[l] ? 0u : (1u << l);
  return bad;
}

// A track's start from its first real point: x = (z, 0, 0), P = diag(R, var I2), and which
// point that was (so it is not used twice).
template <typename V, typename IO> inline void initial(const KbStep& a, Block b, Gaussian<V>& g, int64_t* first_point) {
  const IO* z = static_cast<const IO*>(a.z);
  const IO* R = static_cast<const IO*>(a.R);
  for (int l = 0; l < width<V>(); ++l) {
    const uint8_t* mask = a.mask + b.idx[l] * a.points;
    first_point[l] = 0;
    for (int64_t p = 0; p < a.points; ++p)
      if (mask[p]) {
        first_point[l] = p;
        break;
      }
  }
  for (int i = 0; i < 6; ++i) {
    for (int j = 0; j < 6; ++j) g.P[i][j] = V{};
    g.x[i] = V{};
  }
  for (int l = 0; l < width<V>(); ++l) {
    const int64_t offset = b.idx[l] * a.points + first_point[l];
    for (int i = 0; i < 4; ++i) {
      g.x[i][l] = z[offset * 4 + i];
      for (int j = 0; j < 4; ++j) g.P[i][j][l] = R[offset * 16 + 4 * i + j];
    }
  }
  g.P[4][4] = g.P[5][5] = splat<V>(a.initial_acceleration_variance);
}

template <typename V> inline void choose(decltype(V{} > V{}) condition, const Gaussian<V>& a, Gaussian<V>& into) {
  for (int i = 0; i < 6; ++i) {
    into.x[i] = condition ? a.x[i] : into.x[i];
    for (int j = 0; j < 6; ++j) into.P[i][j] = condition ? a.P[i][j] : into.P[i][j];
  }
}

// Point p's z and R, and whether it updates: real, and not the point a new track started from
// (written to the updates output).
template <typename V, typename IO, typename M>
inline M load_point(const KbStep& a, Block b, int64_t p, const int64_t* first_point, M is_init, V z[4], V R[4][4]) {
  const IO* zs = static_cast<const IO*>(a.z);
  const IO* Rs = static_cast<const IO*>(a.R);
  for (int i = 0; i < 4; ++i) {
    z[i] = load<V>(zs, 4 * a.points, 4 * p + i, b);
    for (int j = 0; j < 4; ++j) R[i][j] = load<V>(Rs, 16 * a.points, 16 * p + 4 * i + j, b);
  }
  V used;
  for (int l = 0; l < width<V>(); ++l) used[l] = first_point[l] == p ? 1 : 0;
  const M valid = load_flag<V>(a.mask, a.points, p, b) & ~((used > 0) & is_init);
  store_flag(a.updates, a.points, p, b, valid);
  return valid;
}

// dt of each lane, 1 where a track starts (its dt is meaningless).
template <typename V, typename IO, typename M> inline V load_dt(const KbStep& a, Block b, M is_init) {
  return is_init ? splat<V>(1) : load<V>(static_cast<const IO*>(a.dt), 1, 0, b);
}

template <typename V, typename IO> inline void store_innovation(const KbStep& a, Block b, int64_t p, const Innovation<V>& in) {
  IO* residual = static_cast<IO*>(a.residual);
  IO* covariance = static_cast<IO*>(a.innovation_cov);
  for (int i = 0; i < 4; ++i) {
    store(residual, 4 * a.points, 4 * p + i, b, in.residual[i]);
    for (int j = 0; j < 4; ++j) store(covariance, 16 * a.points, 16 * p + 4 * i + j, b, in.covariance[i][j]);
  }
  store(static_cast<IO*>(a.log_likelihood), a.points, p, b, in.log_likelihood);
}

// Computes the step of the block's tracks in precision S; returns the lanes (bits) whose
// covariances are not factorable.
template <typename S, typename IO> uint32_t kalman_block(const KbStep& a, Block b) {
  using V = typename Simd<S>::V;
  Gaussian<V> g, start;
  int64_t first_point[width<V>()];
  initial<V, IO>(a, b, start, first_point);
  const auto is_init = load_flag<V>(a.is_init, 1, 0, b);
  if (a.has_state) {
    load_gaussian<V>(static_cast<const IO*>(a.state_in), static_cast<const IO*>(a.cov_in), 0, 1, b, g);
    const V dt = load_dt<V, IO>(a, b, is_init);
    predict(a.models[0], dt, g);
    choose(is_init, start, g);
  } else {
    g = start;
  }
  store_gaussian(static_cast<IO*>(a.prior_state), static_cast<IO*>(a.prior_cov), 0, 1, b, g);
  for (int64_t p = 0; p < a.points; ++p) {
    V z[4], R[4][4];
    const auto valid = load_point<V, IO>(a, b, p, first_point, is_init, z, R);
    Innovation<V> innovation;
    update(g, z, R, valid, innovation);
    store_innovation<V, IO>(a, b, p, innovation);
  }
  store_gaussian(static_cast<IO*>(a.post_state), static_cast<IO*>(a.post_cov), 0, 1, b, g);
  return failing_lanes(factorable(g.P), b);
}

// Moment matching of a mixture of r Gaussians over their first D entries: weights w[j],
// means mean_of(j)[d], covariances cov_of(j, d, e).
template <int D, typename V, typename Mean, typename Cov>
inline void combine(int r, const V* w, Mean mean_of, Cov cov_of, V mean[D], V out[D][D]) {
  for (int d = 0; d < D; ++d) {
    mean[d] = V{};
    for (int j = 0; j < r; ++j) mean[d] += w[j] * mean_of(j)[d];
  }
  for (int d = 0; d < D; ++d)
    for (int e = d; e < D; ++e) {
      V total = V{};
      for (int j = 0; j < r; ++j) total += w[j] * (cov_of(j, d, e) + (mean_of(j)[d] - mean[d]) * (mean_of(j)[e] - mean[e]));
      out[d][e] = out[e][d] = total;
    }
}

template <typename V> inline void combine_models(int r, const V* w, const Gaussian<V>* models, Gaussian<V>& out) {
  combine<6>(r, w, [&](int j) { return models[j].x; }, [&](int j, int d, int e) { return models[j].P[d][e]; }, out.x, out.P);
}

template <typename S, typename IO> uint32_t imm_block(const KbStep& a, Block b) {
  using V = typename Simd<S>::V;
  const int r = int(a.n_models);
  const V tiny = splat<V>(std::numeric_limits<S>::min());
  Gaussian<V> start, model[kMaxModels];
  int64_t first_point[width<V>()];
  initial<V, IO>(a, b, start, first_point);
  const auto is_init = load_flag<V>(a.is_init, 1, 0, b);
  V c_bar[kMaxModels];
  for (int j = 0; j < r; ++j) c_bar[j] = splat<V>(a.initial_probabilities[j]);
  if (a.has_state) {
    V mu[kMaxModels];
    Gaussian<V> previous[kMaxModels];
    for (int i = 0; i < r; ++i) {
      mu[i] = load<V>(static_cast<const IO*>(a.prob_in), r, i, b);
      load_gaussian<V>(static_cast<const IO*>(a.state_in), static_cast<const IO*>(a.cov_in), i, r, b, previous[i]);
    }
    const V dt = load_dt<V, IO>(a, b, is_init);
    for (int j = 0; j < r; ++j) {
      V predicted = V{}, weights[kMaxModels];
      for (int i = 0; i < r; ++i) predicted += mu[i] * S(a.transition[i * r + j]);  // c_bar_j = sum_i mu_i p_ij
      for (int i = 0; i < r; ++i) weights[i] = S(a.transition[i * r + j]) * mu[i] / vmax(predicted, tiny);  // mu_{i|j}
      combine_models(r, weights, previous, model[j]);
      predict(a.models[j], dt, model[j]);
      choose(is_init, start, model[j]);
      c_bar[j] = is_init ? c_bar[j] : predicted;
    }
  } else {
    for (int j = 0; j < r; ++j) model[j] = start;
  }
  Gaussian<V> combined;
  combine_models(r, c_bar, model, combined);
  store_gaussian(static_cast<IO*>(a.prior_state), static_cast<IO*>(a.prior_cov), 0, 1, b, combined);
  for (int j = 0; j < r; ++j) store(static_cast<IO*>(a.prior_prob), r, j, b, c_bar[j]);

  V log_weight[kMaxModels], weight[kMaxModels];  // weight = exp(log_weight), kept to save exps
  for (int j = 0; j < r; ++j) {
    weight[j] = vmax(c_bar[j], tiny);
    log_weight[j] = vlog(weight[j]);
  }
  for (int64_t p = 0; p < a.points; ++p) {
    V z[4], R[4][4];
    const auto valid = load_point<V, IO>(a, b, p, first_point, is_init, z, R);
    // The mixture's predictive moments for this point (for NIS and its likelihood): the
    // models' priors weighted by the current mode probabilities.
    V prior_position[kMaxModels][4];
    for (int j = 0; j < r; ++j)
      for (int d = 0; d < 4; ++d) prior_position[j][d] = model[j].x[d];
    Innovation<V> innovation[kMaxModels], mixture;
    for (int j = 0; j < r; ++j) update(model[j], z, R, valid, innovation[j]);
    V predicted_z[4];
    combine<4>(r, weight, [&](int j) { return prior_position[j]; },
               [&](int j, int d, int e) { return innovation[j].covariance[d][e]; }, predicted_z, mixture.covariance);
    for (int i = 0; i < 4; ++i) mixture.residual[i] = valid ? z[i] - predicted_z[i] : V{};
    V joint[kMaxModels], scaled[kMaxModels], largest = splat<V>(-std::numeric_limits<S>::infinity()), sum = V{};
    for (int j = 0; j < r; ++j) {
      joint[j] = log_weight[j] + innovation[j].log_likelihood;
      largest = vmax(largest, joint[j]);
    }
    for (int j = 0; j < r; ++j) {
      scaled[j] = vexp(joint[j] - largest);
      sum += scaled[j];
    }
    const V log_total = largest + vlog(sum), inverse_sum = splat<V>(1) / sum;
    mixture.log_likelihood = valid ? log_total : V{};
    for (int j = 0; j < r; ++j) {
      log_weight[j] = valid ? joint[j] - log_total : log_weight[j];
      weight[j] = valid ? scaled[j] * inverse_sum : weight[j];
    }
    store_innovation<V, IO>(a, b, p, mixture);
  }
  auto ok = V{} == V{};
  for (int j = 0; j < r; ++j) {
    store(static_cast<IO*>(a.prob), r, j, b, weight[j]);
    store_gaussian(static_cast<IO*>(a.model_state), static_cast<IO*>(a.model_cov), j, r, b, model[j]);
    ok = ok & factorable(model[j].P);
  }
  combine_models(r, weight, model, combined);
  store_gaussian(static_cast<IO*>(a.post_state), static_cast<IO*>(a.post_cov), 0, 1, b, combined);
  ok = ok & factorable(combined.P);
  return failing_lanes(ok, b);
}

template <typename IO, uint32_t (*Compute)(const KbStep&, Block), uint32_t (*Repair)(const KbStep&, Block)>
int64_t run_tracks(const KbStep& a, int64_t begin, int64_t end) {
  int64_t repaired = 0;
  for_each_block<lanes<IO>()>(begin, end, [&](Block b) {
    const uint32_t bad = Compute(a, b);
    if (!bad || Repair == nullptr || !a.fallback) return;
    int64_t redo[kMaxLanes];
    int n = 0;
    for (int l = 0; l < b.count; ++l)
      if (bad >> l & 1) redo[n++] = b.idx[l];
    for_each_block<lanes<double>()>(0, n, [&](Block chunk) {
      int64_t tracks[kMaxLanes];
      for (int l = 0; l < lanes<double>(); ++l) tracks[l] = redo[chunk.idx[l]];
      Repair(a, Block{tracks, chunk.count});
    });
    repaired += n;
  });
  return repaired;
}

template <typename IO, uint32_t (*Compute)(const KbStep&, Block), uint32_t (*Repair)(const KbStep&, Block)>
void run(KbStep& a) {
  constexpr int64_t kMinTracksPerThread = 2048;  // below this a thread costs more than it saves
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(a.threads, a.n / kMinTracksPerThread));
  std::vector<int64_t> repaired(threads, 0);
  parallel_parts<lanes<IO>()>(a.n, threads, [&](int64_t part, int64_t begin, int64_t end) {
    repaired[part] = run_tracks<IO, Compute, Repair>(a, begin, end);
  });
  a.repaired = 0;
  for (auto value : repaired) a.repaired += value;
}

}  // namespace

void kb_kalman_step_float32(KbStep& a) { run<float, kalman_block<float, float>, kalman_block<double, float>>(a); }
void kb_kalman_step_float64(KbStep& a) { run<double, kalman_block<double, double>, nullptr>(a); }
void kb_imm_step_float32(KbStep& a) { run<float, imm_block<float, float>, imm_block<double, float>>(a); }
void kb_imm_step_float64(KbStep& a) { run<double, imm_block<double, double>, nullptr>(a); }
void kb_stream_copy(void* to, const void* from, size_t bytes) { stream_copy(to, from, bytes); }
void kb_stream_fence() { stream_fence(); }
