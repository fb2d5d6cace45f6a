// KalmanNet's backward on the CPU (training; loaded by estimators/native_kalmannet.py): the
// adjoints of the recurrence of kalmannet.cpp in reverse time, per block of tracks, from the
// tape its forward recorded. Tested equal to torch's autograd through estimators/kalmannet.py.

#include "kalmannet.h"

namespace {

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

// Where one GRU's forward values and backward deltas lie on the tape.
struct GruTape {
  int input, hidden, gates, delta_input, delta_hidden;
};
constexpr GruTape kGruTapeQ{kTapeA5, kTapeHq, kTapeGatesQ, kTapeDgiQ, kTapeDghQ};
constexpr GruTape kGruTapeSigma{kTapeSigmaIn, kTapeHsigma, kTapeGatesSigma, kTapeDgiSigma, kTapeDghSigma};
constexpr GruTape kGruTapeS{kTapeSIn, kTapeHs, kTapeGatesS, kTapeDgiS, kTapeDghS};

// gru_backward for the GRU whose weights start at `first_weight`, reading its input (into x),
// old hidden state and gates from the tape and writing its deltas there.
template <typename V, typename S, typename M>
inline void gru_backward_taped(const Network<S>& net, int first_weight, const GruTape& fields, int n_in, int H, BackwardWorkspace<V>& bw,
                               const TapeSlot<S>& slot, M keep, V* x, const V* h_new_bar, V* x_bar, V* h_bar) {
  slot.get_rows(fields.input, n_in, x);
  slot.get_rows(fields.hidden, H, bw.h_old);
  slot.get_rows(fields.gates, 4 * H, bw.gates);
  gru_backward(net.gru(first_weight), n_in, H, bw.gates, bw.h_old, h_new_bar, bw.dgi.data(), bw.dgh.data(), x_bar, h_bar);
  slot.put_rows(fields.delta_input, 3 * H, keep, bw.dgi.data());
  slot.put_rows(fields.delta_hidden, 3 * H, keep, bw.dgh.data());
}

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
  gru_backward_taped(net, kGruSWih, kGruTapeS, s_width, kN * kN, bw, slot, keep, bw.s_in.data(), bw.h_s_bar, bw.d_s_in.data(), h_s_bar);
  relu_backward(bw.s_in.data() + kN * kN, bw.d_s_in.data() + kN * kN, bw.d_wide.data(), 2 * kN * net.in_mult);
  slot.put_rows(kTapeD7, 2 * kN * net.in_mult, keep, bw.d_wide.data());
  dense_backward<false>(w[kFc7W], 2 * kN, 2 * kN * net.in_mult, bw.d_wide.data(), bw.small_bar);
  for (int i = 0; i < kN; ++i) f2_bar[i] = bw.small_bar[kN + i];  // F1 has no parameter upstream
  relu_backward(bw.s_in.data(), bw.d_s_in.data(), bw.d1, kN * kN);
  slot.put_rows(kTapeD1, kN * kN, keep, bw.d1);
  dense_backward<true>(w[kFc1W], kM * kM, kN * kN, bw.d1, bw.out_sigma_bar);
  // GRU_Σ (its output out_Σ), then FC6 (F3).
  gru_backward_taped(net, kGruSigmaWih, kGruTapeSigma, kM * kM + wide, kM * kM, bw, slot, keep, bw.sigma_in.data(), bw.out_sigma_bar,
                     bw.d_sigma_in.data(), h_sigma_bar);
  for (int i = 0; i < kM * kM; ++i) bw.h_q_bar[i] = h_q_bar[i] + bw.d_sigma_in[i];
  relu_backward(bw.sigma_in.data() + kM * kM, bw.d_sigma_in.data() + kM * kM, bw.d_wide.data(), wide);
  slot.put_rows(kTapeD6, wide, keep, bw.d_wide.data());
  dense_backward<false>(w[kFc6W], kM, wide, bw.d_wide.data(), f3_bar);
  // GRU_Q, then FC5 (F4).
  gru_backward_taped(net, kGruQWih, kGruTapeQ, wide, kM * kM, bw, slot, keep, bw.a5.data(), bw.h_q_bar, bw.d_wide.data(), h_q_bar);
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
    for (int i = 0; i < kStateSizes[k]; ++i) adjoint[k][i] = V{};
  for (int64_t t = T - 1; t >= 0; --t) {
    for (int k = 0; k < kStates; ++k)
      for (int i = 0; i < kStateSizes[k]; ++i) add_gradient<V, S>(a.grad_state[k], T * kStateSizes[k], t * kStateSizes[k] + i, b, adjoint[k][i]);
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
        for (int i = 0; i < kStateSizes[k]; ++i) adjoint[k][i] = valid ? adjoint[k][i] : saved[k][i];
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
      for (int i = 0; i < kStateSizes[k]; ++i) adjoint[k][i] = restart ? V{} : adjoint[k][i];
  }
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

void kb_kalmannet_backward_float32(const KbKalmanNet& a) { run_kalmannet_backward<float>(a); }
void kb_kalmannet_backward_float64(const KbKalmanNet& a) { run_kalmannet_backward<double>(a); }
