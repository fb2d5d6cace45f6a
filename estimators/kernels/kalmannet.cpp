// Fused CPU kernel of KalmanNet's inference over a whole sequence (loaded by estimators/native.py).
//
// The same equations as estimators/kalmannet.py (the reference; the tests compare the two):
// per step the prediction x = F x, then one learned-gain update per point, the gain network of
// architecture #2 evaluated on SIMD vectors with one lane per track. Every product is
// "broadcast one weight, multiply a vector of tracks", so a layer is a loop of fused
// multiply-adds whose accumulators stay in registers; FC2, 85% of the arithmetic, is done in
// chunks of its hidden layer so that the hidden values never leave the L1 cache. The whole
// time loop of a block of tracks runs here, its recurrent state in a small workspace; threads
// split the blocks. Nothing here is differentiable: training takes the torch path.

#include "simd.h"

#pragma GCC optimize("fp-contract=fast")  // a * b + c as one FMA: the point of the layout

extern "C" {
// Weights in the computation dtype and torch's layouts (Linear [out, in], GRUCell [3H, in]
// with gates r, z, n), except FC2's output weight, given transposed [fc2_hidden, 24].
enum KbWeight : int {
  kFc5W, kFc5B, kGruQWih, kGruQWhh, kGruQBih, kGruQBhh, kFc6W, kFc6B,
  kGruSigmaWih, kGruSigmaWhh, kGruSigmaBih, kGruSigmaBhh, kFc1W, kFc1B, kFc7W, kFc7B,
  kGruSWih, kGruSWhh, kGruSBih, kGruSBhh, kFc2HiddenW, kFc2HiddenB, kFc2OutWT, kFc2OutB,
  kFc3W, kFc3B, kFc4W, kFc4B, kWeights
};

// The recurrent state, in the order of KalmanNet.state_keys: posterior, h_Q, h_Σ, h_S, last
// posterior, previous posterior, last prior, last measurement.
enum KbState : int { kPosterior, kHiddenQ, kHiddenSigma, kHiddenS, kLastPosterior, kPreviousPosterior, kLastPrior, kLastZ, kStates };

// All arrays contiguous, tracks outermost. Inputs [n, T, ...]: z [P, 4], transition [6, 6],
// init_state [6], updates [P] (which points update), is_init. state_in [n, d] (when
// has_state); outputs [n, T, d] for every state, prior_state [n, T, 6], gain [n, T, P, 6, 4]
// and residual [n, T, P, 4] (zero where a point does not update). With `covariances`, also the
// covariances the gains imply (estimators/implied_covariance.py), from R [n, T, P, 4, 4] and
// init_cov [n, T, 6, 6]: prior_cov and post_cov [n, T, 6, 6], innovation_cov [n, T, P, 4, 4],
// log_likelihood [n, T, P], covariance_valid [n, T], innovation_valid [n, T, P].
struct KbKalmanNet {
  int64_t n, steps, points, has_state, threads, in_mult, fc2_hidden, covariances;
  const void* weights[kWeights];
  const void *initial_q, *initial_sigma, *initial_s, *state_scale;  // state_scale: null for ones
  const void *z, *transition, *init_state, *R, *init_cov;
  const uint8_t *updates, *is_init;
  const void* state_in[kStates];
  void* state_out[kStates];
  void *prior_state, *gain, *residual, *prior_cov, *post_cov, *innovation_cov, *log_likelihood;
  uint8_t *covariance_valid, *innovation_valid;
};
}

namespace {

constexpr int kM = 6, kN = 4, kGain = kM * kN;
constexpr int kStateDims[kStates] = {kM, kM * kM, kM * kM, kN * kN, kM, kM, kM, kN};
constexpr int kChunk = 64;  // FC2 hidden units computed before they are consumed

template <typename V> inline V relu(V x) { return x < Scalar<V>(0) ? V{} : x; }  // NaN stays NaN, as torch's
template <typename V> inline V sigmoid(V x) { return splat<V>(1) / (splat<V>(1) + vexp(-x)); }
template <typename V> inline V vtanh(V x) { return splat<V>(1) - splat<V>(2) / (splat<V>(1) + vexp(x + x)); }

// y[j] = bias[j] + sum_k W[j, k] x[k] for J consecutive rows: J accumulators, one load of x[k]
// per J multiply-adds, the weight broadcast from memory. J = 16 hides the multiply-add latency
// and keeps the loads per multiply-add near 1 (measured 25% faster than J = 8 on FC2).
template <int J, bool Relu, typename V, typename S> inline void dense_rows(const S* W, const S* bias, int n_in, const V* x, V* y) {
  V acc[J];
#pragma GCC unroll 16
  for (int j = 0; j < J; ++j) acc[j] = splat<V>(bias[j]);
  for (int k = 0; k < n_in; ++k) {
    const V xk = x[k];
#pragma GCC unroll 16
    for (int j = 0; j < J; ++j) acc[j] += W[j * n_in + k] * xk;
  }
#pragma GCC unroll 16
  for (int j = 0; j < J; ++j) y[j] = Relu ? relu(acc[j]) : acc[j];
}

// A Linear layer (optionally + ReLU) on a vector of tracks: y = W x + b.
template <bool Relu, typename V, typename S> inline void dense(const S* W, const S* bias, int n_in, int n_out, const V* x, V* y) {
  const int wide = n_out / 16 * 16, narrow = n_out / 4 * 4;
  for (int j = 0; j < wide; j += 16) dense_rows<16, Relu>(W + j * n_in, bias + j, n_in, x, y + j);
  for (int j = wide; j < narrow; j += 4) dense_rows<4, Relu>(W + j * n_in, bias + j, n_in, x, y + j);
  for (int j = narrow; j < n_out; ++j) dense_rows<1, Relu>(W + j * n_in, bias + j, n_in, x, y + j);
}

template <typename S> struct Gru {
  const S *wih, *whh, *bih, *bhh;
};

// torch.gru_cell: r = σ(W_ir x + b_ir + W_hr h + b_hr), z likewise, n = tanh(W_in x + b_in +
// r (W_hn h + b_hn)), h' = (1 - z) n + z h.
template <typename V, typename S> inline void gru(const Gru<S>& w, int n_in, int n_hidden, const V* x, const V* h, V* out, V* gi, V* gh) {
  dense<false>(w.wih, w.bih, n_in, 3 * n_hidden, x, gi);
  dense<false>(w.whh, w.bhh, n_hidden, 3 * n_hidden, h, gh);
  for (int j = 0; j < n_hidden; ++j) {
    const V r = sigmoid(gi[j] + gh[j]), z = sigmoid(gi[n_hidden + j] + gh[n_hidden + j]);
    const V candidate = vtanh(gi[2 * n_hidden + j] + r * gh[2 * n_hidden + j]);
    out[j] = candidate + z * (h[j] - candidate);
  }
}

template <typename V> inline void normalise(V* x, int d) {
  constexpr double kEps = 1e-12;  // F.normalize's eps, as the reference
  V sum = V{};
  for (int i = 0; i < d; ++i) sum += x[i] * x[i];
  const V inverse_norm = splat<V>(1) / vmax(vsqrt(sum), splat<V>(kEps));
  for (int i = 0; i < d; ++i) x[i] = x[i] * inverse_norm;
}

// One block's recurrent state and the network's intermediate vectors. The concatenations of
// GainNetwork.forward are laid out contiguously, so that each layer reads one array.
template <typename V> struct Workspace {
  explicit Workspace(int in_mult)
      : fc5(kM * in_mult), sigma_in(kM * kM + kM * in_mult), s_in(kN * kN + 2 * kN * in_mult),
        gates_in(3 * kM * kM), gates_hidden(3 * kM * kM), hidden(kChunk) {}
  V state[kStates][kM * kM];
  V features_f4[kM], features_f3[kM], features_f12[2 * kN];
  std::vector<V> fc5, sigma_in, s_in, gates_in, gates_hidden, hidden;  // sigma_in = [h_Q', FC6]; s_in = [FC1, FC7]
  V fc2_in[kM * kM + kN * kN];  // [out_Σ, h_S']
  V fc3_in[kN * kN + kGain];    // [h_S', gain]
  V fc4_in[2 * kM * kM];        // [out_Σ, FC3]
  V new_hidden_sigma[kM * kM];
};

template <typename S> struct Network {
  explicit Network(const KbKalmanNet& a) : in_mult(int(a.in_mult)), fc2_hidden(int(a.fc2_hidden)) {
    for (int i = 0; i < kWeights; ++i) w[i] = static_cast<const S*>(a.weights[i]);
  }
  Gru<S> gru(int first) const { return {w[first], w[first + 1], w[first + 2], w[first + 3]}; }
  int in_mult, fc2_hidden;
  const S* w[kWeights];
};

// GainNetwork.forward on the features in ws, the hidden states in ws.state; the candidate
// h_Q, h_Σ, h_S land in ws.sigma_in[0:36], ws.new_hidden_sigma, ws.fc2_in[36:52].
template <typename V, typename S> inline void gain_network(const Network<S>& net, Workspace<V>& ws, V gain[kGain]) {
  const auto& w = net.w;
  const int wide = kM * net.in_mult;
  V* new_hidden_q = ws.sigma_in.data();
  dense<true>(w[kFc5W], w[kFc5B], kM, wide, ws.features_f4, ws.fc5.data());
  gru(net.gru(kGruQWih), wide, kM * kM, ws.fc5.data(), ws.state[kHiddenQ], new_hidden_q, ws.gates_in.data(), ws.gates_hidden.data());
  dense<true>(w[kFc6W], w[kFc6B], kM, wide, ws.features_f3, ws.sigma_in.data() + kM * kM);
  V* out_sigma = ws.fc2_in;
  gru(net.gru(kGruSigmaWih), kM * kM + wide, kM * kM, ws.sigma_in.data(), ws.state[kHiddenSigma], out_sigma, ws.gates_in.data(), ws.gates_hidden.data());
  dense<true>(w[kFc1W], w[kFc1B], kM * kM, kN * kN, out_sigma, ws.s_in.data());
  dense<true>(w[kFc7W], w[kFc7B], 2 * kN, 2 * kN * net.in_mult, ws.features_f12, ws.s_in.data() + kN * kN);
  V* new_hidden_s = ws.fc2_in + kM * kM;
  gru(net.gru(kGruSWih), kN * kN + 2 * kN * net.in_mult, kN * kN, ws.s_in.data(), ws.state[kHiddenS], new_hidden_s, ws.gates_in.data(), ws.gates_hidden.data());

  // FC2 = Linear(52 -> H) + ReLU + Linear(H -> 24), a chunk of the hidden layer at a time; the
  // output layer's accumulators stay in registers.
  constexpr int fc2_in = kM * kM + kN * kN;
  V acc[kGain];
#pragma GCC unroll 24
  for (int i = 0; i < kGain; ++i) acc[i] = splat<V>(w[kFc2OutB][i]);
  for (int start = 0; start < net.fc2_hidden; start += kChunk) {
    const int count = std::min(kChunk, net.fc2_hidden - start);
    dense<true>(w[kFc2HiddenW] + start * fc2_in, w[kFc2HiddenB] + start, fc2_in, count, ws.fc2_in, ws.hidden.data());
    const S* out_weight = w[kFc2OutWT] + start * kGain;
    for (int j = 0; j < count; ++j) {
      const V h = ws.hidden[j];
#pragma GCC unroll 24
      for (int i = 0; i < kGain; ++i) acc[i] += out_weight[j * kGain + i] * h;
    }
  }
  for (int i = 0; i < kGain; ++i) gain[i] = acc[i];

  // Backward flow: FC4's output, not the Σ-GRU's, is the next h_Σ.
  for (int i = 0; i < kN * kN; ++i) ws.fc3_in[i] = new_hidden_s[i];
  for (int i = 0; i < kGain; ++i) ws.fc3_in[kN * kN + i] = gain[i];
  for (int i = 0; i < kM * kM; ++i) ws.fc4_in[i] = out_sigma[i];
  dense<true>(w[kFc3W], w[kFc3B], kN * kN + kGain, kM * kM, ws.fc3_in, ws.fc4_in + kM * kM);
  dense<true>(w[kFc4W], w[kFc4B], 2 * kM * kM, kM * kM, ws.fc4_in, ws.new_hidden_sigma);
}


// What one update's gain implies given R (estimators/implied_covariance.py): S = (I - HK)^-1 R by
// Gaussian elimination with partial pivoting (as LAPACK's solve; NaN where a pivot is 0), the
// observed and acceleration-observed blocks of the prior (S - R, K_a S) and posterior (HKR,
// K_a R), symmetrised, and the innovation's log-likelihood.
template <typename V> struct Implied {
  V innovation[4][4], prior_observed[4][4], prior_cross[2][4], posterior_observed[4][4], posterior_cross[2][4];
  V log_likelihood;
  decltype(V{} > V{}) innovation_valid, posterior_valid;
};

template <typename V> inline V vabs(V x) { return x < Scalar<V>(0) ? -x : x; }

template <typename V> inline auto factor_checked(const V S[4][4], V L[4][4], V inverse_diagonal[4]) {
  auto ok = cholesky<4>(S, L, inverse_diagonal);
  for (int j = 0; j < 4; ++j) ok = ok & (L[j][j] <= std::numeric_limits<Scalar<V>>::max());  // finite, as torch checks
  return ok;
}

template <typename V> inline void implied_covariance(const V gain[kGain], const V R[4][4], const V residual[4], Implied<V>& out) {
  using S = Scalar<V>;
  V M[4][8];  // [I - K_obs | R]
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      M[i][j] = splat<V>(i == j) - gain[i * kN + j];
      M[i][4 + j] = R[i][j];
    }
  auto invertible = V{} == V{};
  for (int k = 0; k < 4; ++k) {
    for (int i = k + 1; i < 4; ++i) {  // bring the largest |pivot| to row k
      const auto larger = vabs(M[i][k]) > vabs(M[k][k]);
      for (int c = k; c < 8; ++c) {
        const V top = M[k][c];
        M[k][c] = larger ? M[i][c] : top;
        M[i][c] = larger ? top : M[i][c];
      }
    }
    invertible = invertible & (M[k][k] != S(0));
    const V inverse_pivot = splat<V>(1) / M[k][k];
    for (int i = k + 1; i < 4; ++i) {
      const V factor = M[i][k] * inverse_pivot;
      for (int c = k + 1; c < 8; ++c) M[i][c] -= factor * M[k][c];
    }
  }
  V X[4][4];
  for (int i = 3; i >= 0; --i) {
    const V inverse_pivot = splat<V>(1) / M[i][i];
    for (int c = 0; c < 4; ++c) {
      V total = M[i][4 + c];
      for (int k = i + 1; k < 4; ++k) total -= M[i][k] * X[k][c];
      X[i][c] = total * inverse_pivot;
    }
  }
  const V nan = splat<V>(std::numeric_limits<S>::quiet_NaN());
  V KR[kM][4];
  for (int i = 0; i < kM; ++i)
    for (int j = 0; j < 4; ++j) {
      V total = V{};
      for (int k = 0; k < 4; ++k) total += gain[i * kN + k] * R[k][j];
      KR[i][j] = total;
    }
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      out.innovation[i][j] = invertible ? S(0.5) * (X[i][j] + X[j][i]) : nan;
      out.posterior_observed[i][j] = S(0.5) * (KR[i][j] + KR[j][i]);
    }
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) out.prior_observed[i][j] = S(0.5) * ((out.innovation[i][j] - R[i][j]) + (out.innovation[j][i] - R[j][i]));
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 4; ++j) {
      V total = V{};
      for (int k = 0; k < 4; ++k) total += gain[(4 + i) * kN + k] * out.innovation[k][j];
      out.prior_cross[i][j] = total;
      out.posterior_cross[i][j] = KR[4 + i][j];
    }
  V L[4][4] = {}, inverse_diagonal[4], L_post[4][4] = {}, inverse_post[4];
  out.innovation_valid = invertible & factor_checked(out.innovation, L, inverse_diagonal);
  out.posterior_valid = factor_checked(out.posterior_observed, L_post, inverse_post);
  out.log_likelihood = out.innovation_valid ? log_likelihood4(L, inverse_diagonal, residual) : nan;
}

// The step's covariances from its updates' implied ones (KalmanNet._covariance_outputs): the
// prior from the first update, the posterior from the last; a restart's is its first point's
// R (zero cross block); a step with neither knows nothing (NaN). The acceleration block is NaN.
template <typename V> struct StepCovariance {
  V prior_observed[4][4], prior_cross[2][4], posterior_observed[4][4], posterior_cross[2][4];
  decltype(V{} > V{}) any_update, posterior_valid;
  void reset() {
    const V nan = splat<V>(std::numeric_limits<Scalar<V>>::quiet_NaN());
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) prior_observed[i][j] = posterior_observed[i][j] = nan;
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 4; ++j) prior_cross[i][j] = posterior_cross[i][j] = nan;
    any_update = posterior_valid = V{} != V{};
  }
  template <typename M> void add(M valid, const Implied<V>& u) {
    const auto first = valid & ~any_update;
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) {
        prior_observed[i][j] = first ? u.prior_observed[i][j] : prior_observed[i][j];
        posterior_observed[i][j] = valid ? u.posterior_observed[i][j] : posterior_observed[i][j];
      }
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 4; ++j) {
        prior_cross[i][j] = first ? u.prior_cross[i][j] : prior_cross[i][j];
        posterior_cross[i][j] = valid ? u.posterior_cross[i][j] : posterior_cross[i][j];
      }
    posterior_valid = valid ? u.posterior_valid : posterior_valid;
    any_update = any_update | valid;
  }
};

template <typename V, typename IO> inline void store_covariance(IO* base, int64_t stride, int64_t offset, Block b, const V observed[4][4], const V cross[2][4]) {
  const V nan = splat<V>(std::numeric_limits<Scalar<V>>::quiet_NaN());
  for (int i = 0; i < kM; ++i)
    for (int j = 0; j < kM; ++j) {
      const V value = i < 4 && j < 4 ? observed[i][j] : i >= 4 && j < 4 ? cross[i - 4][j] : i < 4 ? cross[j - 4][i] : nan;
      store(base, stride, offset + i * kM + j, b, value);
    }
}

template <typename V, typename S, typename M> void store_step_covariance(const KbKalmanNet& a, Block b, int64_t t, M is_init, StepCovariance<V>& c) {
  const int64_t T = a.steps;
  V start[4][4], zero[2][4] = {};
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) start[i][j] = load<V>(static_cast<const S*>(a.init_cov), T * 36, t * 36 + i * kM + j, b);
  V prior_observed[4][4], prior_cross[2][4], posterior_observed[4][4], posterior_cross[2][4];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      prior_observed[i][j] = is_init ? start[i][j] : c.prior_observed[i][j];
      posterior_observed[i][j] = c.any_update ? c.posterior_observed[i][j] : is_init ? start[i][j] : c.posterior_observed[i][j];
    }
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 4; ++j) {
      prior_cross[i][j] = is_init ? zero[i][j] : c.prior_cross[i][j];
      posterior_cross[i][j] = c.any_update ? c.posterior_cross[i][j] : is_init ? zero[i][j] : c.posterior_cross[i][j];
    }
  store_covariance(static_cast<S*>(a.prior_cov), T * 36, t * 36, b, prior_observed, prior_cross);
  store_covariance(static_cast<S*>(a.post_cov), T * 36, t * 36, b, posterior_observed, posterior_cross);
  store_flag(a.covariance_valid, T, t, b, c.any_update ? c.posterior_valid : is_init);
}

template <typename V, typename S, typename M> void store_innovation(const KbKalmanNet& a, Block b, int64_t tp, M valid, const Implied<V>& u) {
  const int64_t stride = a.steps * a.points;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j)  // S is a placeholder I where no update happened (as the Kalman filter pads)
      store(static_cast<S*>(a.innovation_cov), stride * 16, tp * 16 + i * 4 + j, b, valid ? u.innovation[i][j] : splat<V>(i == j));
  store(static_cast<S*>(a.log_likelihood), stride, tp, b, valid ? u.log_likelihood : V{});
  store_flag(a.innovation_valid, stride, tp, b, valid & u.innovation_valid);
}

template <typename M> inline bool any_lane(M mask, Block b) {
  for (int l = 0; l < b.count; ++l)
    if (mask[l]) return true;
  return false;
}

template <typename S, typename V> void kalmannet_block(const KbKalmanNet& a, const Network<S>& net, Workspace<V>& ws, Block b) {
  const int64_t T = a.steps, P = a.points;
  const S* scale = static_cast<const S*>(a.state_scale);
  const S* initial[3] = {static_cast<const S*>(a.initial_q), static_cast<const S*>(a.initial_sigma), static_cast<const S*>(a.initial_s)};
  auto& state = ws.state;
  if (a.has_state)
    for (int k = 0; k < kStates; ++k)
      for (int i = 0; i < kStateDims[k]; ++i) state[k][i] = load<V>(static_cast<const S*>(a.state_in[k]), kStateDims[k], i, b);

  for (int64_t t = 0; t < T; ++t) {
    // Predict, or (re)start: x0 from the first point, hidden states from Q0, Σ0, S0.
    V init[kM], x[kM];
    for (int i = 0; i < kM; ++i) init[i] = load<V>(static_cast<const S*>(a.init_state), T * kM, t * kM + i, b);
    const auto is_init = load_flag<V>(a.is_init, T, t, b);
    auto restart = is_init;
    if (t == 0 && !a.has_state) restart = V{} == V{};  // nothing to continue from
    StepCovariance<V> step_covariance;
    step_covariance.reset();
    if (t > 0 || a.has_state) {
      const S* F = static_cast<const S*>(a.transition);
      for (int i = 0; i < kM; ++i) {
        V sum = V{};
        for (int k = 0; k < kM; ++k) sum += load<V>(F, T * kM * kM, (t * kM + i) * kM + k, b) * state[kPosterior][k];
        x[i] = sum;
      }
    }
    if (any_lane(restart, b)) {
      for (int i = 0; i < kM; ++i) {
        x[i] = restart ? init[i] : x[i];
        for (int k : {kLastPosterior, kPreviousPosterior, kLastPrior}) state[k][i] = restart ? init[i] : state[k][i];
      }
      for (int i = 0; i < kN; ++i) state[kLastZ][i] = restart ? init[i] : state[kLastZ][i];
      for (int h = 0; h < 3; ++h)
        for (int i = 0; i < kStateDims[kHiddenQ + h]; ++i) state[kHiddenQ + h][i] = restart ? splat<V>(initial[h][i]) : state[kHiddenQ + h][i];
    }
    for (int i = 0; i < kM; ++i) store(static_cast<S*>(a.prior_state), T * kM, t * kM + i, b, x[i]);

    for (int64_t p = 0; p < P; ++p) {
      const int64_t tp = t * P + p;
      const auto valid = load_flag<V>(a.updates, T * P, tp, b);
      V residual[kN], gain[kGain];
      if (!any_lane(valid, b)) {  // nothing in this block updates: the state stays as it is
        for (int i = 0; i < kGain; ++i) store(static_cast<S*>(a.gain), T * P * kGain, tp * kGain + i, b, V{});
        for (int i = 0; i < kN; ++i) store(static_cast<S*>(a.residual), T * P * kN, tp * kN + i, b, V{});
        if (a.covariances) store_innovation<V, S>(a, b, tp, valid, Implied<V>{});
        continue;
      }
      V z[kN];
      for (int i = 0; i < kN; ++i) {
        z[i] = load<V>(static_cast<const S*>(a.z), T * P * kN, tp * kN + i, b);
        residual[i] = z[i] - x[i];
        ws.features_f12[i] = z[i] - state[kLastZ][i];  // F1
        ws.features_f12[kN + i] = residual[i];         // F2
      }
      for (int i = 0; i < kM; ++i) {
        ws.features_f3[i] = state[kLastPosterior][i] - state[kPreviousPosterior][i];
        ws.features_f4[i] = state[kLastPosterior][i] - state[kLastPrior][i];
      }
      if (scale != nullptr) {
        for (int i = 0; i < kN; ++i) {
          ws.features_f12[i] = ws.features_f12[i] / scale[i];
          ws.features_f12[kN + i] = ws.features_f12[kN + i] / scale[i];
        }
        for (int i = 0; i < kM; ++i) {
          ws.features_f3[i] = ws.features_f3[i] / scale[i];
          ws.features_f4[i] = ws.features_f4[i] / scale[i];
        }
      }
      normalise(ws.features_f12, kN);
      normalise(ws.features_f12 + kN, kN);
      normalise(ws.features_f3, kM);
      normalise(ws.features_f4, kM);
      gain_network(net, ws, gain);
      if (scale != nullptr)  // K = D K~ D_H^-1, physical units
        for (int i = 0; i < kM; ++i)
          for (int j = 0; j < kN; ++j) gain[i * kN + j] = gain[i * kN + j] * scale[i] / scale[j];

      // Commit where this point is real: a masked point changes nothing.
      for (int i = 0; i < kM; ++i) {
        V correction = V{};
        for (int j = 0; j < kN; ++j) correction += gain[i * kN + j] * residual[j];
        const V updated = x[i] + correction;
        state[kPreviousPosterior][i] = valid ? state[kLastPosterior][i] : state[kPreviousPosterior][i];
        state[kLastPosterior][i] = valid ? updated : state[kLastPosterior][i];
        state[kLastPrior][i] = valid ? x[i] : state[kLastPrior][i];
        x[i] = valid ? updated : x[i];
      }
      for (int i = 0; i < kN; ++i) state[kLastZ][i] = valid ? z[i] : state[kLastZ][i];
      for (int i = 0; i < kM * kM; ++i) {
        state[kHiddenQ][i] = valid ? ws.sigma_in[i] : state[kHiddenQ][i];
        state[kHiddenSigma][i] = valid ? ws.new_hidden_sigma[i] : state[kHiddenSigma][i];
      }
      for (int i = 0; i < kN * kN; ++i) state[kHiddenS][i] = valid ? ws.fc2_in[kM * kM + i] : state[kHiddenS][i];
      for (int i = 0; i < kGain; ++i) store(static_cast<S*>(a.gain), T * P * kGain, tp * kGain + i, b, valid ? gain[i] : V{});
      for (int i = 0; i < kN; ++i) store(static_cast<S*>(a.residual), T * P * kN, tp * kN + i, b, valid ? residual[i] : V{});
      if (a.covariances) {
        V R[4][4];
        for (int i = 0; i < 4; ++i)
          for (int j = 0; j < 4; ++j) R[i][j] = load<V>(static_cast<const S*>(a.R), T * P * 16, tp * 16 + i * 4 + j, b);
        Implied<V> implied;
        implied_covariance(gain, R, residual, implied);
        step_covariance.add(valid, implied);
        store_innovation<V, S>(a, b, tp, valid, implied);
      }
    }
    if (a.covariances) store_step_covariance<V, S>(a, b, t, is_init, step_covariance);
    for (int i = 0; i < kM; ++i) state[kPosterior][i] = x[i];
    for (int k = 0; k < kStates; ++k)
      for (int i = 0; i < kStateDims[k]; ++i) store(static_cast<S*>(a.state_out[k]), T * kStateDims[k], t * kStateDims[k] + i, b, state[k][i]);
  }
}

template <typename S> void run_kalmannet(const KbKalmanNet& a) {
  using V = typename Simd<S>::V;
  constexpr int L = lanes<S>();
  const Network<S> net(a);
  parallel_parts<L>(a.n, a.threads, [&](int64_t, int64_t begin, int64_t end) {
    Workspace<V> ws(net.in_mult);  // per thread, reused by every block
    for_each_block<L>(begin, end, [&](Block b) { kalmannet_block<S>(a, net, ws, b); });
  });
}

}  // namespace

extern "C" {
int64_t kb_kalmannet_weights() { return kWeights; }
void kb_kalmannet_float32(const KbKalmanNet* a) { run_kalmannet<float>(*a); }
void kb_kalmannet_float64(const KbKalmanNet* a) { run_kalmannet<double>(*a); }
}
