// KalmanNet's forward on the CPU over whole sequences (loaded by estimators/native_kalmannet.py).
//
// The same equations as estimators/kalmannet.py (the reference; the tests compare the two):
// per step the prediction x = F x, then one learned-gain update per point, the gain network of
// architecture #2 evaluated on SIMD vectors with one lane per track (kalmannet.h). Every
// product is "broadcast one weight, multiply a vector of tracks", so a layer is a loop of fused
// multiply-adds whose accumulators stay in registers; FC2, 85% of the arithmetic, is done in
// chunks of its hidden layer so that the hidden values never leave the L1 cache. The whole
// time loop of a block of tracks runs here, its recurrent state in a small workspace; threads
// split the blocks. With a tape it also records what the backward (kalmannet_backward.cpp)
// needs; with `covariances` it computes the covariances the gains imply.

#include "kalmannet.h"

namespace {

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


template <typename S, typename V> void kalmannet_block(const KbKalmanNet& a, const Network<S>& net, Workspace<V>& ws, Block b) {
  const int64_t T = a.steps, P = a.points;
  const S* scale = static_cast<const S*>(a.state_scale);
  const S* initial[3] = {static_cast<const S*>(a.initial_q), static_cast<const S*>(a.initial_sigma), static_cast<const S*>(a.initial_s)};
  const Tape<S> tape(a);
  auto& state = ws.state;
  if (a.has_state)
    for (int k = 0; k < kStates; ++k)
      for (int i = 0; i < kStateSizes[k]; ++i) state[k][i] = load<V>(static_cast<const S*>(a.state_in[k]), kStateSizes[k], i, b);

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
        for (int i = 0; i < kStateSizes[kHiddenQ + h]; ++i) state[kHiddenQ + h][i] = restart ? splat<V>(initial[h][i]) : state[kHiddenQ + h][i];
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
      for (int i = 0; i < kStateSizes[k]; ++i) store(static_cast<S*>(a.state_out[k]), T * kStateSizes[k], t * kStateSizes[k] + i, b, state[k][i]);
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

}  // namespace

int64_t kb_kalmannet_lanes(bool double_precision) { return double_precision ? lanes<double>() : lanes<float>(); }
void kb_kalmannet_float32(const KbKalmanNet& a) { run_kalmannet<float>(a); }
void kb_kalmannet_float64(const KbKalmanNet& a) { run_kalmannet<double>(a); }
