// KalmanNet on the CPU: what the forward (kalmannet.cpp) and the backward (kalmannet_backward.cpp)
// kernels share: the gain network's layers on SIMD vectors (one lane per
// track) and the training tape. Registered as operators by ops.cpp.
#pragma once

#include "kernels.h"
#include "simd.h"

#pragma GCC optimize("fp-contract=fast")  // a * b + c as one FMA: the point of the layout


namespace {

constexpr int kM = 6, kN = 4, kGain = kM * kN;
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
      : base(static_cast<S*>(a.tape)), deltas(static_cast<S*>(a.tape_deltas)), stride(a.steps * a.points * a.n_pad),
        offsets(a.tape_offsets) {}
  // The forward's fields lie in `base`, the backward's deltas (kTapeD5 on) in `deltas`.
  S* row(int64_t r) const { return r < offsets[kTapeD5] ? base + r * stride : deltas + (r - offsets[kTapeD5]) * stride; }
  S* at(int field, int row_in_field, int64_t column) const { return row(offsets[field] + row_in_field) + column; }
  void zero(int first_field, int end_field, int64_t column, int count) const {
    for (int64_t r = offsets[first_field]; r < offsets[end_field]; ++r) std::memset(row(r) + column, 0, count * sizeof(S));
  }
  S* base;
  S* deltas;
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


template <typename M> inline bool any_lane(M mask, Block b) {
  for (int l = 0; l < b.count; ++l)
    if (mask[l]) return true;
  return false;
}

}  // namespace
