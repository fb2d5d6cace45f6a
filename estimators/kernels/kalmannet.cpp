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
// Training (tape != null): the forward also writes what the backward needs into the tape,
// rows [offsets[field], offsets[field + 1]) per KbTape field, one column per (step, point,
// track) of a sequence padded to whole blocks, u = (t P + p) n_pad + track; the backward
// reads it and the output gradients (grad_*, null where zero) and writes the deltas of every
// layer's pre-activations into the tape's last fields, zero where a point did not update.
// The weight gradients are then products delta X^T over all columns (done by the caller),
// except FC2's: its 2080 hidden values per update are recomputed in the backward and its
// gradients accumulated there (grad_fc2: hidden weight, hidden bias, output weight, output
// bias, torch layouts), which saves writing and reading two rows of 2080 per column.
enum KbTape : int {
  kTapeF4, kTapeF3, kTapeF12, kTapeNorms, kTapeA5, kTapeHq, kTapeGatesQ, kTapeSigmaIn, kTapeHsigma, kTapeGatesSigma,
  kTapeSIn, kTapeHs, kTapeGatesS, kTapeFc2In, kTapeFc3In, kTapeFc4In, kTapeHsigmaNew,
  kTapeD5, kTapeDgiQ, kTapeDghQ, kTapeD6, kTapeDgiSigma, kTapeDghSigma, kTapeD1, kTapeD7, kTapeDgiS, kTapeDghS,
  kTapeD2b, kTapeD3, kTapeD4, kTapeFields
};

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
  void* tape;
  int64_t n_pad;                // tracks padded to whole blocks
  const int64_t* tape_offsets;  // [kTapeFields + 1]
  const void* grad_state[kStates];
  const void *grad_prior, *grad_gain, *grad_residual;
  void* grad_fc2[4];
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
  for (int j = 0; j < J; ++j) acc[j] = bias != nullptr ? splat<V>(bias[j]) : V{};
  for (int k = 0; k < n_in; ++k) {
    const V xk = x[k];
#pragma GCC unroll 16
    for (int j = 0; j < J; ++j) acc[j] += W[j * n_in + k] * xk;
  }
#pragma GCC unroll 16
  for (int j = 0; j < J; ++j) y[j] = Relu ? relu(acc[j]) : acc[j];
}

// A Linear layer (optionally + ReLU) on a vector of tracks: y = W x + b (b null: no bias).
template <bool Relu, typename V, typename S> inline void dense(const S* W, const S* bias, int n_in, int n_out, const V* x, V* y) {
  const int wide = n_out / 16 * 16, narrow = n_out / 4 * 4;
  auto b = [bias](int j) { return bias != nullptr ? bias + j : nullptr; };
  for (int j = 0; j < wide; j += 16) dense_rows<16, Relu>(W + j * n_in, b(j), n_in, x, y + j);
  for (int j = wide; j < narrow; j += 4) dense_rows<4, Relu>(W + j * n_in, b(j), n_in, x, y + j);
  for (int j = narrow; j < n_out; ++j) dense_rows<1, Relu>(W + j * n_in, b(j), n_in, x, y + j);
}

template <typename S> struct Gru {
  const S *wih, *whh, *bih, *bhh;
};

// torch.gru_cell: r = σ(W_ir x + b_ir + W_hr h + b_hr), z likewise, n = tanh(W_in x + b_in +
// r (W_hn h + b_hn)), h' = (1 - z) n + z h.
// gates [4H] receives r, z, n and W_hn h + b_hn, what the backward needs.
template <typename V, typename S> inline void gru(const Gru<S>& w, int n_in, int n_hidden, const V* x, const V* h, V* out, V* gi, V* gh, V* gates) {
  dense<false>(w.wih, w.bih, n_in, 3 * n_hidden, x, gi);
  dense<false>(w.whh, w.bhh, n_hidden, 3 * n_hidden, h, gh);
  for (int j = 0; j < n_hidden; ++j) {
    const V r = sigmoid(gi[j] + gh[j]), z = sigmoid(gi[n_hidden + j] + gh[n_hidden + j]);
    const V candidate = vtanh(gi[2 * n_hidden + j] + r * gh[2 * n_hidden + j]);
    out[j] = candidate + z * (h[j] - candidate);
    gates[j] = r, gates[n_hidden + j] = z, gates[2 * n_hidden + j] = candidate, gates[3 * n_hidden + j] = gh[2 * n_hidden + j];
  }
}

constexpr double kFeatureEps = 1e-12;  // F.normalize's eps, as the reference

// x / max(|x|, eps) in place; returns |x|.
template <typename V> inline V normalise(V* x, int d) {
  V sum = V{};
  for (int i = 0; i < d; ++i) sum += x[i] * x[i];
  const V norm = vsqrt(sum), inverse_norm = splat<V>(1) / vmax(norm, splat<V>(kFeatureEps));
  for (int i = 0; i < d; ++i) x[i] = x[i] * inverse_norm;
  return norm;
}

// One block's recurrent state and the network's intermediate vectors. The concatenations of
// GainNetwork.forward are laid out contiguously, so that each layer reads one array.
template <typename V> struct Workspace {
  explicit Workspace(int in_mult)
      : fc5(kM * in_mult), sigma_in(kM * kM + kM * in_mult), s_in(kN * kN + 2 * kN * in_mult),
        gates_in(3 * kM * kM), gates_hidden(3 * kM * kM), hidden(kChunk) {}
  V state[kStates][kM * kM];
  V features_f4[kM], features_f3[kM], features_f12[2 * kN], norms[3];  // norms of F2, F3, F4
  V gates_q[4 * kM * kM], gates_sigma[4 * kM * kM], gates_s[4 * kN * kN];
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


// The training tape (see KbTape): one column per (step, point, track), a block's lanes
// contiguous. Stores keep only the lanes whose point updates and that are real tracks (not
// the padding of a last block), zero elsewhere, so that padding never reaches a gradient.
template <typename S> struct Tape {
  explicit Tape(const KbKalmanNet& a)
      : base(static_cast<S*>(a.tape)), stride(a.steps * a.points * a.n_pad), offsets(a.tape_offsets) {}
  S* at(int field, int row, int64_t column) const { return base + (offsets[field] + row) * stride + column; }
  void zero(int first_field, int end_field, int64_t column, int count) const {
    for (int64_t row = offsets[first_field]; row < offsets[end_field]; ++row) std::memset(base + row * stride + column, 0, count * sizeof(S));
  }
  S* base;
  int64_t stride;
  const int64_t* offsets;
};

template <typename S> struct TapeSlot {
  const Tape<S>& tape;
  int64_t column;
  int count;  // real lanes
  template <typename V, typename M> void put(int field, int row, M keep, V v) const {
    stream(tape.at(field, row, column), keep & real<V>() ? v : V{});  // the tape is read back a whole pass later
  }
  template <typename V, typename M> void put_rows(int field, int rows, M keep, const V* v) const {
    for (int i = 0; i < rows; ++i) put(field, i, keep, v[i]);
  }
  template <typename V> V get(int field, int row) const {
    V v;
    std::memcpy(&v, tape.at(field, row, column), sizeof(V));
    return v;
  }
  template <typename V> void get_rows(int field, int rows, V* v) const {
    for (int i = 0; i < rows; ++i) v[i] = get<V>(field, i);
  }
  template <typename V> auto real() const {
    V lane;
    for (int l = 0; l < width<V>(); ++l) lane[l] = Scalar<V>(l);
    return lane < Scalar<V>(count);
  }
};

// GainNetwork.forward on the features in ws, the hidden states in ws.state; the candidate
// h_Q, h_Σ, h_S land in ws.sigma_in[0:36], ws.new_hidden_sigma, ws.fc2_in[36:52].
template <typename V, typename S> inline void gain_network(const Network<S>& net, Workspace<V>& ws, V gain[kGain]) {
  const auto& w = net.w;
  const int wide = kM * net.in_mult;
  V* new_hidden_q = ws.sigma_in.data();
  dense<true>(w[kFc5W], w[kFc5B], kM, wide, ws.features_f4, ws.fc5.data());
  gru(net.gru(kGruQWih), wide, kM * kM, ws.fc5.data(), ws.state[kHiddenQ], new_hidden_q, ws.gates_in.data(), ws.gates_hidden.data(), ws.gates_q);
  dense<true>(w[kFc6W], w[kFc6B], kM, wide, ws.features_f3, ws.sigma_in.data() + kM * kM);
  V* out_sigma = ws.fc2_in;
  gru(net.gru(kGruSigmaWih), kM * kM + wide, kM * kM, ws.sigma_in.data(), ws.state[kHiddenSigma], out_sigma, ws.gates_in.data(), ws.gates_hidden.data(), ws.gates_sigma);
  dense<true>(w[kFc1W], w[kFc1B], kM * kM, kN * kN, out_sigma, ws.s_in.data());
  dense<true>(w[kFc7W], w[kFc7B], 2 * kN, 2 * kN * net.in_mult, ws.features_f12, ws.s_in.data() + kN * kN);
  V* new_hidden_s = ws.fc2_in + kM * kM;
  gru(net.gru(kGruSWih), kN * kN + 2 * kN * net.in_mult, kN * kN, ws.s_in.data(), ws.state[kHiddenS], new_hidden_s, ws.gates_in.data(), ws.gates_hidden.data(), ws.gates_s);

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

// The forward's part of the tape, after gain_network: every layer's input and what the
// backward of ReLU, GRU and normalisation needs.
template <typename V, typename S, typename M> inline void record_forward(const Network<S>& net, const Workspace<V>& ws, const TapeSlot<S>& slot, M keep) {
  const int wide = kM * net.in_mult;
  slot.put_rows(kTapeF4, kM, keep, ws.features_f4);
  slot.put_rows(kTapeF3, kM, keep, ws.features_f3);
  slot.put_rows(kTapeF12, 2 * kN, keep, ws.features_f12);
  slot.put_rows(kTapeNorms, 3, keep, ws.norms);
  slot.put_rows(kTapeA5, wide, keep, ws.fc5.data());
  slot.put_rows(kTapeHq, kM * kM, keep, ws.state[kHiddenQ]);
  slot.put_rows(kTapeGatesQ, 4 * kM * kM, keep, ws.gates_q);
  slot.put_rows(kTapeSigmaIn, kM * kM + wide, keep, ws.sigma_in.data());
  slot.put_rows(kTapeHsigma, kM * kM, keep, ws.state[kHiddenSigma]);
  slot.put_rows(kTapeGatesSigma, 4 * kM * kM, keep, ws.gates_sigma);
  slot.put_rows(kTapeSIn, kN * kN + 2 * kN * net.in_mult, keep, ws.s_in.data());
  slot.put_rows(kTapeHs, kN * kN, keep, ws.state[kHiddenS]);
  slot.put_rows(kTapeGatesS, 4 * kN * kN, keep, ws.gates_s);
  slot.put_rows(kTapeFc2In, kM * kM + kN * kN, keep, ws.fc2_in);
  slot.put_rows(kTapeFc3In, kN * kN + kGain, keep, ws.fc3_in);
  slot.put_rows(kTapeFc4In, 2 * kM * kM, keep, ws.fc4_in);
  slot.put_rows(kTapeHsigmaNew, kM * kM, keep, ws.new_hidden_sigma);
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
  const Tape<S> tape(a);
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
        if (tape.base) tape.zero(kTapeF4, kTapeD5, (t * P + p) * a.n_pad + b.idx[0], width<V>());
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
      ws.norms[0] = normalise(ws.features_f12 + kN, kN);
      ws.norms[1] = normalise(ws.features_f3, kM);
      ws.norms[2] = normalise(ws.features_f4, kM);
      const TapeSlot<S> slot{tape, (t * P + p) * a.n_pad + b.idx[0], b.count};
      gain_network(net, ws, gain);
      if (tape.base) record_forward(net, ws, slot, valid);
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


// ---------------------------------------------------------------------------------------
// Backward (training): the adjoints of the recurrence in reverse time, per block of tracks.

// dx[k] (+)= sum_j W[j, k] dy[j] for K consecutive columns of W [n_out, n_in].
template <int K, bool Accumulate, typename V, typename S> inline void dense_backward_columns(const S* W, int n_in, int n_out, const V* dy, V* dx) {
  V acc[K];
#pragma GCC unroll 16
  for (int k = 0; k < K; ++k) acc[k] = Accumulate ? dx[k] : V{};
  for (int j = 0; j < n_out; ++j) {
    const V d = dy[j];
#pragma GCC unroll 16
    for (int k = 0; k < K; ++k) acc[k] += W[j * n_in + k] * d;
  }
#pragma GCC unroll 16
  for (int k = 0; k < K; ++k) dx[k] = acc[k];
}

// The data gradient of y = W x: dx (+)= W^T dy.
template <bool Accumulate, typename V, typename S> inline void dense_backward(const S* W, int n_in, int n_out, const V* dy, V* dx) {
  const int wide = n_in / 16 * 16, narrow = n_in / 4 * 4;
  for (int k = 0; k < wide; k += 16) dense_backward_columns<16, Accumulate>(W + k, n_in, n_out, dy, dx + k);
  for (int k = wide; k < narrow; k += 4) dense_backward_columns<4, Accumulate>(W + k, n_in, n_out, dy, dx + k);
  for (int k = narrow; k < n_in; ++k) dense_backward_columns<1, Accumulate>(W + k, n_in, n_out, dy, dx + k);
}

// ReLU's backward from its output: dy where y > 0.
template <typename V> inline void relu_backward(const V* y, const V* dy, V* dx, int d) {
  for (int i = 0; i < d; ++i) dx[i] = y[i] > Scalar<V>(0) ? dy[i] : V{};
}

// torch.gru_cell's backward: from the adjoint of h' and the gates (r, z, n, W_hn h + b_hn) to
// the deltas of W_ih x + b_ih and W_hh h + b_hh, and the adjoints of x and h.
template <typename V, typename S>
inline void gru_backward(const Gru<S>& w, int n_in, int H, const V* gates, const V* h, const V* h_new_bar, V* dgi, V* dgh, V* x_bar, V* h_bar) {
  for (int j = 0; j < H; ++j) {
    const V r = gates[j], z = gates[H + j], n = gates[2 * H + j], hn = gates[3 * H + j], hb = h_new_bar[j];
    const V n_pre = hb * (splat<V>(1) - z) * (splat<V>(1) - n * n);
    const V dr = n_pre * hn * r * (splat<V>(1) - r), dz = hb * (h[j] - n) * z * (splat<V>(1) - z);
    dgi[j] = dgh[j] = dr;
    dgi[H + j] = dgh[H + j] = dz;
    dgi[2 * H + j] = n_pre;
    dgh[2 * H + j] = n_pre * r;
    h_bar[j] = hb * z;
  }
  dense_backward<false>(w.wih, n_in, 3 * H, dgi, x_bar);
  dense_backward<true>(w.whh, H, 3 * H, dgh, h_bar);
}

// x = y max(|x|, eps): from the adjoint of y = x / max(|x|, eps) to that of x.
template <typename V> inline void normalise_backward(const V* y, V norm, const V* y_bar, V* x_bar, int d) {
  V dot = V{};
  for (int i = 0; i < d; ++i) dot += y[i] * y_bar[i];
  const auto clamped = norm <= Scalar<V>(kFeatureEps);
  const V inverse = splat<V>(1) / vmax(norm, splat<V>(kFeatureEps));
  for (int i = 0; i < d; ++i) x_bar[i] = inverse * (clamped ? y_bar[i] : y_bar[i] - y[i] * dot);
}

template <typename V> struct BackwardWorkspace {
  explicit BackwardWorkspace(int in_mult)
      : sigma_in(kM * kM + kM * in_mult), s_in(kN * kN + 2 * kN * in_mult), a5(kM * in_mult), d_sigma_in(kM * kM + kM * in_mult),
        d_s_in(kN * kN + 2 * kN * in_mult), d_wide(2 * kN * in_mult), dgi(3 * kM * kM), dgh(3 * kM * kM), hidden(kChunk), d_hidden(kChunk) {}
  V adjoint[kStates][kM * kM];
  V gates[4 * kM * kM], h_old[kM * kM], fc2_in[kM * kM + kN * kN], fc3_in[kN * kN + kGain], fc4_in[2 * kM * kM], h_sigma_new[kM * kM];
  V d_fc4_in[2 * kM * kM], d4[kM * kM], d3[kM * kM], d_fc3_in[kN * kN + kGain], d_gain[kGain], d_fc2_in[kM * kM + kN * kN];
  V out_sigma_bar[kM * kM], h_s_bar[kN * kN], h_q_bar[kM * kM], d1[kN * kN], small_bar[2 * kN];
  std::vector<V> sigma_in, s_in, a5, d_sigma_in, d_s_in, d_wide, dgi, dgh, hidden, d_hidden;
};


// FC2's weight gradients of one thread. An update contributes sum over lanes l of
// d_hidden[j][l] x[l][:] to hidden-weight row j (its bias as column 52: x[l][52] = 1) and
// hidden[j][l] d_gain[l][:] to output-weight column j: the lanes' inputs are transposed once
// per update, then every product broadcasts one lane of a delta against a row of them, four
// rows of the gradient in registers at a time.
template <typename V> struct Fc2Gradient {
  using S = Scalar<V>;
  static constexpr int L = width<V>();
  static constexpr int kIn = kM * kM + kN * kN, kInVectors = (kIn + 1 + L - 1) / L, kOutVectors = (kGain + L - 1) / L;
  explicit Fc2Gradient(int hidden) : hidden_weight(size_t(hidden) * kInVectors), out_weight(size_t(hidden) * kOutVectors), out_bias(kGain, 0) {}
  void transpose_inputs(const V* x, int n_in, const V* d_gain, decltype(V{} > V{}) kept) {
    for (int l = 0; l < L; ++l) {
      S* row = reinterpret_cast<S*>(inputs[l]);
      S* delta = reinterpret_cast<S*>(deltas[l]);
      for (int k = 0; k < kInVectors * L; ++k) row[k] = k < n_in ? x[k][l] : k == n_in && kept[l] ? S(1) : S(0);
      for (int i = 0; i < kOutVectors * L; ++i) delta[i] = i < kGain ? d_gain[i][l] : S(0);
    }
    for (int i = 0; i < kGain; ++i)
      for (int l = 0; l < L; ++l) out_bias[i] += d_gain[i][l];
  }
  template <int R, int C> static inline void outer(V* rows, const V* coefficient, const V (*x)[C]) {
    V acc[R][C];
    for (int r = 0; r < R; ++r)
      for (int c = 0; c < C; ++c) acc[r][c] = rows[r * C + c];
    for (int l = 0; l < L; ++l) {
      V xl[C];
      for (int c = 0; c < C; ++c) xl[c] = x[l][c];
#pragma GCC unroll 4
      for (int r = 0; r < R; ++r) {
        const S s = coefficient[r][l];
        for (int c = 0; c < C; ++c) acc[r][c] += s * xl[c];
      }
    }
    for (int r = 0; r < R; ++r)
      for (int c = 0; c < C; ++c) rows[r * C + c] = acc[r][c];
  }
  void accumulate(int start, int count, const V* hidden, const V* d_hidden) {
    int j = 0;
    for (; j + 4 <= count; j += 4) {
      outer<4, kInVectors>(&hidden_weight[size_t(start + j) * kInVectors], d_hidden + j, inputs);
      outer<4, kOutVectors>(&out_weight[size_t(start + j) * kOutVectors], hidden + j, deltas);
    }
    for (; j < count; ++j) {
      outer<1, kInVectors>(&hidden_weight[size_t(start + j) * kInVectors], d_hidden + j, inputs);
      outer<1, kOutVectors>(&out_weight[size_t(start + j) * kOutVectors], hidden + j, deltas);
    }
  }
  std::vector<V> hidden_weight, out_weight;  // [hidden][kInVectors], [hidden][kOutVectors], zero-initialised
  std::vector<S> out_bias;
  V inputs[L][kInVectors], deltas[L][kOutVectors];
};

// GainNetwork's backward for one update. In: the adjoints of the gain (network units) and of
// the new h_Q, h_Σ, h_S (bw.adjoint); out: those of the old hidden states (bw.adjoint) and
// of the normalised features F2, F3, F4. Every layer's delta goes to the tape.
template <typename V, typename S, typename M>
inline void gain_network_backward(const Network<S>& net, BackwardWorkspace<V>& bw, Fc2Gradient<V>& grad, const TapeSlot<S>& slot, M keep,
                                  const V gain_bar[kGain], V f2_bar[kN], V f3_bar[kM], V f4_bar[kM]) {
  const auto& w = net.w;
  const int wide = kM * net.in_mult, s_width = kN * kN + 2 * kN * net.in_mult, fc2_in = kM * kM + kN * kN;
  V* h_q_bar = bw.adjoint[kHiddenQ];
  V* h_sigma_bar = bw.adjoint[kHiddenSigma];
  V* h_s_bar = bw.adjoint[kHiddenS];
  // FC4 (its output is the new h_Σ) and FC3.
  slot.get_rows(kTapeHsigmaNew, kM * kM, bw.h_sigma_new);
  slot.get_rows(kTapeFc4In, 2 * kM * kM, bw.fc4_in);
  slot.get_rows(kTapeFc3In, kN * kN + kGain, bw.fc3_in);
  relu_backward(bw.h_sigma_new, h_sigma_bar, bw.d4, kM * kM);
  slot.put_rows(kTapeD4, kM * kM, keep, bw.d4);
  dense_backward<false>(w[kFc4W], 2 * kM * kM, kM * kM, bw.d4, bw.d_fc4_in);
  relu_backward(bw.fc4_in + kM * kM, bw.d_fc4_in + kM * kM, bw.d3, kM * kM);
  slot.put_rows(kTapeD3, kM * kM, keep, bw.d3);
  dense_backward<false>(w[kFc3W], kN * kN + kGain, kM * kM, bw.d3, bw.d_fc3_in);
  for (int i = 0; i < kGain; ++i) bw.d_gain[i] = gain_bar[i] + bw.d_fc3_in[kN * kN + i];
  slot.put_rows(kTapeD2b, kGain, keep, bw.d_gain);
  // FC2, a chunk of its hidden layer at a time: the hidden values recomputed from its input,
  // its weight gradients accumulated here (lanes summed by accumulate_outer).
  slot.get_rows(kTapeFc2In, fc2_in, bw.fc2_in);
  const auto kept = keep & slot.template real<V>();
  for (int i = 0; i < kGain; ++i) bw.d_gain[i] = kept ? bw.d_gain[i] : V{};
  grad.transpose_inputs(bw.fc2_in, fc2_in, bw.d_gain, kept);
  for (int start = 0; start < net.fc2_hidden; start += kChunk) {
    const int count = std::min(kChunk, net.fc2_hidden - start);
    dense<true>(w[kFc2HiddenW] + start * fc2_in, w[kFc2HiddenB] + start, fc2_in, count, bw.fc2_in, bw.hidden.data());
    dense<false>(w[kFc2OutWT] + start * kGain, static_cast<const S*>(nullptr), kGain, count, bw.d_gain, bw.d_hidden.data());
    for (int j = 0; j < count; ++j) bw.hidden[j] = kept ? bw.hidden[j] : V{};
    relu_backward(bw.hidden.data(), bw.d_hidden.data(), bw.d_hidden.data(), count);
    grad.accumulate(start, count, bw.hidden.data(), bw.d_hidden.data());
    if (start == 0)
      dense_backward<false>(w[kFc2HiddenW], fc2_in, count, bw.d_hidden.data(), bw.d_fc2_in);
    else
      dense_backward<true>(w[kFc2HiddenW] + start * fc2_in, fc2_in, count, bw.d_hidden.data(), bw.d_fc2_in);
  }
  for (int i = 0; i < kM * kM; ++i) bw.out_sigma_bar[i] = bw.d_fc4_in[i] + bw.d_fc2_in[i];
  for (int i = 0; i < kN * kN; ++i) bw.h_s_bar[i] = h_s_bar[i] + bw.d_fc3_in[i] + bw.d_fc2_in[kM * kM + i];
  // GRU_S, then FC7 (F1 ⊕ F2) and FC1 (out_Σ).
  slot.get_rows(kTapeSIn, s_width, bw.s_in.data());
  slot.get_rows(kTapeHs, kN * kN, bw.h_old);
  slot.get_rows(kTapeGatesS, 4 * kN * kN, bw.gates);
  gru_backward(net.gru(kGruSWih), s_width, kN * kN, bw.gates, bw.h_old, bw.h_s_bar, bw.dgi.data(), bw.dgh.data(), bw.d_s_in.data(), h_s_bar);
  slot.put_rows(kTapeDgiS, 3 * kN * kN, keep, bw.dgi.data());
  slot.put_rows(kTapeDghS, 3 * kN * kN, keep, bw.dgh.data());
  relu_backward(bw.s_in.data() + kN * kN, bw.d_s_in.data() + kN * kN, bw.d_wide.data(), 2 * kN * net.in_mult);
  slot.put_rows(kTapeD7, 2 * kN * net.in_mult, keep, bw.d_wide.data());
  dense_backward<false>(w[kFc7W], 2 * kN, 2 * kN * net.in_mult, bw.d_wide.data(), bw.small_bar);
  for (int i = 0; i < kN; ++i) f2_bar[i] = bw.small_bar[kN + i];  // F1 has no parameter upstream
  relu_backward(bw.s_in.data(), bw.d_s_in.data(), bw.d1, kN * kN);
  slot.put_rows(kTapeD1, kN * kN, keep, bw.d1);
  dense_backward<true>(w[kFc1W], kM * kM, kN * kN, bw.d1, bw.out_sigma_bar);
  // GRU_Σ (its output out_Σ), then FC6 (F3).
  slot.get_rows(kTapeSigmaIn, kM * kM + wide, bw.sigma_in.data());
  slot.get_rows(kTapeHsigma, kM * kM, bw.h_old);
  slot.get_rows(kTapeGatesSigma, 4 * kM * kM, bw.gates);
  gru_backward(net.gru(kGruSigmaWih), kM * kM + wide, kM * kM, bw.gates, bw.h_old, bw.out_sigma_bar, bw.dgi.data(), bw.dgh.data(),
               bw.d_sigma_in.data(), h_sigma_bar);
  slot.put_rows(kTapeDgiSigma, 3 * kM * kM, keep, bw.dgi.data());
  slot.put_rows(kTapeDghSigma, 3 * kM * kM, keep, bw.dgh.data());
  for (int i = 0; i < kM * kM; ++i) bw.h_q_bar[i] = h_q_bar[i] + bw.d_sigma_in[i];
  relu_backward(bw.sigma_in.data() + kM * kM, bw.d_sigma_in.data() + kM * kM, bw.d_wide.data(), wide);
  slot.put_rows(kTapeD6, wide, keep, bw.d_wide.data());
  dense_backward<false>(w[kFc6W], kM, wide, bw.d_wide.data(), f3_bar);
  // GRU_Q, then FC5 (F4).
  slot.get_rows(kTapeA5, wide, bw.a5.data());
  slot.get_rows(kTapeHq, kM * kM, bw.h_old);
  slot.get_rows(kTapeGatesQ, 4 * kM * kM, bw.gates);
  gru_backward(net.gru(kGruQWih), wide, kM * kM, bw.gates, bw.h_old, bw.h_q_bar, bw.dgi.data(), bw.dgh.data(), bw.d_wide.data(), h_q_bar);
  slot.put_rows(kTapeDgiQ, 3 * kM * kM, keep, bw.dgi.data());
  slot.put_rows(kTapeDghQ, 3 * kM * kM, keep, bw.dgh.data());
  relu_backward(bw.a5.data(), bw.d_wide.data(), bw.d_wide.data(), wide);
  slot.put_rows(kTapeD5, wide, keep, bw.d_wide.data());
  dense_backward<false>(w[kFc5W], kM, wide, bw.d_wide.data(), f4_bar);
}

template <typename V, typename S> inline void add_gradient(const void* grad, int64_t stride, int64_t offset, Block b, V& into) {
  if (grad != nullptr) into += load<V>(static_cast<const S*>(grad), stride, offset, b);
}

template <typename S, typename V>
void kalmannet_backward_block(const KbKalmanNet& a, const Network<S>& net, BackwardWorkspace<V>& bw, Fc2Gradient<V>& grad, Block b) {
  const int64_t T = a.steps, P = a.points;
  const S* scale = static_cast<const S*>(a.state_scale);
  const Tape<S> tape(a);
  auto& adjoint = bw.adjoint;
  for (int k = 0; k < kStates; ++k)
    for (int i = 0; i < kStateDims[k]; ++i) adjoint[k][i] = V{};
  for (int64_t t = T - 1; t >= 0; --t) {
    for (int k = 0; k < kStates; ++k)
      for (int i = 0; i < kStateDims[k]; ++i) add_gradient<V, S>(a.grad_state[k], T * kStateDims[k], t * kStateDims[k] + i, b, adjoint[k][i]);
    for (int64_t p = P - 1; p >= 0; --p) {
      const int64_t tp = t * P + p;
      const auto valid = load_flag<V>(a.updates, T * P, tp, b);
      const TapeSlot<S> slot{tape, tp * a.n_pad + b.idx[0], b.count};
      if (!any_lane(valid, b)) {
        tape.zero(kTapeD5, kTapeFields, slot.column, width<V>());
        continue;
      }
      V gain[kGain], residual[kN], x_new_bar[kM], gain_bar[kGain], residual_bar[kN];
      for (int i = 0; i < kGain; ++i) gain[i] = load<V>(static_cast<const S*>(a.gain), T * P * kGain, tp * kGain + i, b);
      for (int j = 0; j < kN; ++j) residual[j] = load<V>(static_cast<const S*>(a.residual), T * P * kN, tp * kN + j, b);
      // x' = lp' = x + K r, pp' = lp, lpr' = x (the commit of a real point).
      for (int i = 0; i < kM; ++i) x_new_bar[i] = adjoint[kPosterior][i] + adjoint[kLastPosterior][i];
      for (int j = 0; j < kN; ++j) {
        V total = V{};
        for (int i = 0; i < kM; ++i) total += gain[i * kN + j] * x_new_bar[i];
        residual_bar[j] = total;
        add_gradient<V, S>(a.grad_residual, T * P * kN, tp * kN + j, b, residual_bar[j]);
      }
      for (int i = 0; i < kM; ++i)
        for (int j = 0; j < kN; ++j) {
          V value = x_new_bar[i] * residual[j];
          add_gradient<V, S>(a.grad_gain, T * P * kGain, tp * kGain + i * kN + j, b, value);
          gain_bar[i * kN + j] = scale != nullptr ? value * scale[i] / scale[j] : value;  // to network units
        }
      V saved[kStates][kM * kM];  // masked lanes keep their adjoints
      std::memcpy(saved, adjoint, sizeof(saved));
      V f2n_bar[kN], f3n_bar[kM], f4n_bar[kM], f_bar[kM], norms[3], features[kM];
      gain_network_backward(net, bw, grad, slot, valid, gain_bar, f2n_bar, f3n_bar, f4n_bar);
      slot.get_rows(kTapeNorms, 3, norms);
      for (int j = 0; j < kN; ++j) features[j] = slot.template get<V>(kTapeF12, kN + j);
      normalise_backward(features, norms[0], f2n_bar, f_bar, kN);
      for (int j = 0; j < kN; ++j) residual_bar[j] += scale != nullptr ? f_bar[j] / scale[j] : f_bar[j];
      V f3_bar[kM], f4_bar[kM];
      slot.get_rows(kTapeF3, kM, features);
      normalise_backward(features, norms[1], f3n_bar, f3_bar, kM);
      slot.get_rows(kTapeF4, kM, features);
      normalise_backward(features, norms[2], f4n_bar, f4_bar, kM);
      for (int i = 0; i < kM; ++i) {
        if (scale != nullptr) f3_bar[i] = f3_bar[i] / scale[i], f4_bar[i] = f4_bar[i] / scale[i];
        // F3 = lp - pp, F4 = lp - lpr, r = z - x[:4].
        const V x_bar = saved[kLastPrior][i] + x_new_bar[i] - (i < kN ? residual_bar[i] : V{});
        adjoint[kPosterior][i] = valid ? x_bar : saved[kPosterior][i];
        adjoint[kLastPosterior][i] = valid ? saved[kPreviousPosterior][i] + f3_bar[i] + f4_bar[i] : saved[kLastPosterior][i];
        adjoint[kPreviousPosterior][i] = valid ? -f3_bar[i] : saved[kPreviousPosterior][i];
        adjoint[kLastPrior][i] = valid ? -f4_bar[i] : saved[kLastPrior][i];
      }
      for (int k : {kHiddenQ, kHiddenSigma, kHiddenS})
        for (int i = 0; i < kStateDims[k]; ++i) adjoint[k][i] = valid ? adjoint[k][i] : saved[k][i];
    }
    for (int i = 0; i < kM; ++i) add_gradient<V, S>(a.grad_prior, T * kM, t * kM + i, b, adjoint[kPosterior][i]);
    // Back through the prediction x = F x_post; a restart depends on nothing before it.
    auto restart = load_flag<V>(a.is_init, T, t, b);
    if (t == 0 && !a.has_state) restart = V{} == V{};
    if (t > 0 || a.has_state) {
      const S* F = static_cast<const S*>(a.transition);
      V previous[kM];
      for (int k = 0; k < kM; ++k) {
        V total = V{};
        for (int i = 0; i < kM; ++i) total += load<V>(F, T * kM * kM, (t * kM + i) * kM + k, b) * adjoint[kPosterior][i];
        previous[k] = total;
      }
      for (int k = 0; k < kM; ++k) adjoint[kPosterior][k] = previous[k];
    }
    for (int k = 0; k < kStates; ++k)
      for (int i = 0; i < kStateDims[k]; ++i) adjoint[k][i] = restart ? V{} : adjoint[k][i];
  }
}

template <typename S> void run_kalmannet(const KbKalmanNet& a) {
  using V = typename Simd<S>::V;
  constexpr int L = lanes<S>();
  const Network<S> net(a);
  parallel_parts<L>(a.n, a.threads, [&](int64_t, int64_t begin, int64_t end) {
    Workspace<V> ws(net.in_mult);  // per thread, reused by every block
    for_each_block<L>(begin, end, [&](Block b) { kalmannet_block<S>(a, net, ws, b); });
    stream_fence();
  });
}

template <typename S> void run_kalmannet_backward(const KbKalmanNet& a) {
  using V = typename Simd<S>::V;
  using Gradient = Fc2Gradient<V>;
  constexpr int L = lanes<S>();
  const Network<S> net(a);
  const int64_t parts = std::max<int64_t>(1, std::min<int64_t>(a.threads, (a.n + L - 1) / L));
  std::vector<Gradient> grads;
  grads.reserve(parts);
  for (int64_t part = 0; part < parts; ++part) grads.emplace_back(net.fc2_hidden);
  parallel_parts<L>(a.n, parts, [&](int64_t part, int64_t begin, int64_t end) {
    BackwardWorkspace<V> bw(net.in_mult);
    for_each_block<L>(begin, end, [&](Block b) { kalmannet_backward_block<S>(a, net, bw, grads[part], b); });
    stream_fence();
  });
  // The threads' FC2 gradients, summed into torch's layouts.
  S* hidden_weight = static_cast<S*>(a.grad_fc2[0]);
  S* hidden_bias = static_cast<S*>(a.grad_fc2[1]);
  S* out_weight = static_cast<S*>(a.grad_fc2[2]);
  S* out_bias = static_cast<S*>(a.grad_fc2[3]);
  constexpr int in = Gradient::kIn;
  for (int j = 0; j < net.fc2_hidden; ++j) {
    for (int k = 0; k <= in; ++k) {
      S total = 0;
      for (const auto& g : grads) total += reinterpret_cast<const S*>(&g.hidden_weight[size_t(j) * Gradient::kInVectors])[k];
      (k < in ? hidden_weight[j * in + k] : hidden_bias[j]) = total;
    }
    for (int i = 0; i < kGain; ++i) {
      S total = 0;
      for (const auto& g : grads) total += reinterpret_cast<const S*>(&g.out_weight[size_t(j) * Gradient::kOutVectors])[i];
      out_weight[i * net.fc2_hidden + j] = total;
    }
  }
  for (int i = 0; i < kGain; ++i) {
    S total = 0;
    for (const auto& g : grads) total += g.out_bias[i];
    out_bias[i] = total;
  }
}

}  // namespace

extern "C" {
int64_t kb_kalmannet_weights() { return kWeights; }
int64_t kb_kalmannet_tape_fields() { return kTapeFields; }
void kb_kalmannet_float32(const KbKalmanNet* a) { run_kalmannet<float>(*a); }
void kb_kalmannet_float64(const KbKalmanNet* a) { run_kalmannet<double>(*a); }
void kb_kalmannet_backward_float32(const KbKalmanNet* a) { run_kalmannet_backward<float>(*a); }
void kb_kalmannet_backward_float64(const KbKalmanNet* a) { run_kalmannet_backward<double>(*a); }
}
