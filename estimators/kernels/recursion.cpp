// The IMM's whole-sequence recursion (a Kalman filter is its one-mode case) and its adjoint:
// the differentiable operator kalmanbench::imm_recursion (registered by ops.cpp, its autograd
// formula by estimators/ops/recursion.py).
//
// The same equations as estimators/dense.py's torch recursion (the reference; the tests
// compare outputs and gradients): per step, mixing with the Markov matrix, model-matched
// prediction, one update with the step's points fused into one measurement, and the mode
// probabilities. Everything runs in float64 on one track at a time (threads split the
// tracks): a track's whole step fits in registers and the L1 cache, where the torch recursion
// pays autograd's per-operation cost on ~200 small tensors a step.
//
// The backward recomputes what it needs from the forward's outputs (no tape): the priors give
// each update's S, K and residual again, the previous posteriors each step's mixture.

#include <cfloat>
#include <cmath>
#include <vector>

#include "kernels.h"

namespace {

constexpr int kD = 6;   // state
constexpr int kZ = 4;   // fused measurement (position, velocity)
constexpr double kLog2Pi = 1.8378770664093453;

struct Modes {  // the r model-matched Gaussians and their probabilities
  double prob[kMaxModels];
  double x[kMaxModels][kD];
  double P[kMaxModels][kD * kD];
};

inline void clear(Modes& m, int64_t r) {
  for (int64_t j = 0; j < r; ++j) {
    m.prob[j] = 0;
    for (int i = 0; i < kD; ++i) m.x[j][i] = 0;
    for (int i = 0; i < kD * kD; ++i) m.P[j][i] = 0;
  }
}

inline void load_modes(Modes& m, int64_t r, const double* prob, const double* x, const double* P) {
  for (int64_t j = 0; j < r; ++j) {
    m.prob[j] = prob[j];
    for (int i = 0; i < kD; ++i) m.x[j][i] = x[kD * j + i];
    for (int i = 0; i < kD * kD; ++i) m.P[j][i] = P[kD * kD * j + i];
  }
}

inline void symmetrise(double* A) {
  for (int i = 0; i < kD; ++i)
    for (int k = i + 1; k < kD; ++k) A[kD * i + k] = A[kD * k + i] = 0.5 * (A[kD * i + k] + A[kD * k + i]);
}

// ---- mixing: c̄_j = Σ_i μ_i p_ij, μ_{i|j} = p_ij μ_i / c̄_j, the mixed x0_j and P0_j ----

inline double clamp_tiny(double c) { return c < DBL_MIN ? DBL_MIN : c; }  // as torch's clamp_min(finfo.tiny)

struct Mixture {
  double c_bar[kMaxModels], clamped[kMaxModels];
  double w[kMaxModels][kMaxModels];  // μ_{i|j}, [i][j]
  double x0[kMaxModels][kD];
};

inline void mix_means(const Modes& prev, int64_t r, const double* pi, Mixture& m) {
  for (int64_t j = 0; j < r; ++j) {
    double c = 0;
    for (int64_t i = 0; i < r; ++i) c += prev.prob[i] * pi[r * i + j];
    m.c_bar[j] = c;
    m.clamped[j] = clamp_tiny(c);
    for (int d = 0; d < kD; ++d) m.x0[j][d] = 0;
    for (int64_t i = 0; i < r; ++i) {
      m.w[i][j] = pi[r * i + j] * prev.prob[i] / m.clamped[j];
      for (int d = 0; d < kD; ++d) m.x0[j][d] += m.w[i][j] * prev.x[i][d];
    }
  }
}

inline void mixed_covariance(const Modes& prev, int64_t r, const Mixture& m, int64_t j, double* P0) {
  for (int e = 0; e < kD * kD; ++e) P0[e] = 0;
  for (int64_t i = 0; i < r; ++i) {
    double d[kD];
    for (int k = 0; k < kD; ++k) d[k] = prev.x[i][k] - m.x0[j][k];
    const double w = m.w[i][j];
    for (int a = 0; a < kD; ++a)
      for (int b = 0; b < kD; ++b) P0[kD * a + b] += w * (prev.P[i][kD * a + b] + d[a] * d[b]);
  }
}

// ---- prediction: x = F x0, P = sym(F P0 Fᵀ + Q) ----

// C = op(A) op(B) for 6x6 row-major matrices, op transposing where asked (C = A, B must not alias).
template <bool TransposeA, bool TransposeB> inline void product(const double* A, const double* B, double* C) {
  for (int a = 0; a < kD; ++a)
    for (int b = 0; b < kD; ++b) {
      double t = 0;
      for (int k = 0; k < kD; ++k) t += (TransposeA ? A[kD * k + a] : A[kD * a + k]) * (TransposeB ? B[kD * b + k] : B[kD * k + b]);
      C[kD * a + b] = t;
    }
}

// y = op(F) x.
template <bool Transpose> inline void apply(const double* F, const double* x, double* y) {
  for (int a = 0; a < kD; ++a) {
    double s = 0;
    for (int k = 0; k < kD; ++k) s += (Transpose ? F[kD * k + a] : F[kD * a + k]) * x[k];
    y[a] = s;
  }
}

inline void predict(const double* F, const double* Q, const double* x0, const double* P0, double* x, double* P) {
  double FP[kD * kD];
  apply<false>(F, x0, x);
  product<false, false>(F, P0, FP);
  product<false, true>(FP, F, P);
  for (int e = 0; e < kD * kD; ++e) P[e] += Q[e];
  symmetrise(P);
}

// ---- the update with H = [I4 0] ----

// S = L Lᵀ; false where S is not positive definite.
inline bool cholesky4(const double* S, double* L) {
  for (int i = 0; i < kZ; ++i)
    for (int k = 0; k <= i; ++k) {
      double s = S[kZ * i + k];
      for (int m = 0; m < k; ++m) s -= L[kZ * i + m] * L[kZ * k + m];
      if (i == k) {
        if (!(s > 0)) return false;
        L[kZ * i + i] = std::sqrt(s);
      } else {
        L[kZ * i + k] = s / L[kZ * k + k];
      }
    }
  for (int i = 0; i < kZ; ++i)
    for (int k = i + 1; k < kZ; ++k) L[kZ * i + k] = 0;
  return true;
}

// B = L⁻¹ B for `columns` columns of a [4, columns] row-major B.
inline void forward_solve(const double* L, double* B, int columns) {
  for (int i = 0; i < kZ; ++i) {
    for (int m = 0; m < i; ++m)
      for (int c = 0; c < columns; ++c) B[columns * i + c] -= L[kZ * i + m] * B[columns * m + c];
    for (int c = 0; c < columns; ++c) B[columns * i + c] /= L[kZ * i + i];
  }
}

// x⁺ = x + Uᵀw, P⁺ = P − UᵀU with U = L⁻¹ P[:4, :], w = L⁻¹ ν; returns log N(ν; 0, S), or
// NaN where S does not factor.
inline double update(const double* z, const double* R, double* x, double* P) {
  double S[kZ * kZ], L[kZ * kZ], B[kZ * (kD + 1)];  // B = [P[:4, :] | ν]
  for (int i = 0; i < kZ; ++i)
    for (int k = 0; k < kZ; ++k) S[kZ * i + k] = P[kD * i + k] + R[kZ * i + k];
  if (!cholesky4(S, L)) return NAN;
  for (int i = 0; i < kZ; ++i) {
    for (int c = 0; c < kD; ++c) B[(kD + 1) * i + c] = P[kD * i + c];
    B[(kD + 1) * i + kD] = z[i] - x[i];
  }
  forward_solve(L, B, kD + 1);
  double quadratic = 0, log_det = 0;
  for (int i = 0; i < kZ; ++i) {
    const double w = B[(kD + 1) * i + kD];
    quadratic += w * w;
    log_det += 2 * std::log(L[kZ * i + i]);
  }
  for (int a = 0; a < kD; ++a) {
    double s = 0;
    for (int i = 0; i < kZ; ++i) s += B[(kD + 1) * i + a] * B[(kD + 1) * i + kD];
    x[a] += s;
    for (int b = a; b < kD; ++b) {
      double t = 0;
      for (int i = 0; i < kZ; ++i) t += B[(kD + 1) * i + a] * B[(kD + 1) * i + b];
      P[kD * a + b] -= t;
      if (b != a) P[kD * b + a] = P[kD * a + b];
    }
  }
  return -0.5 * (quadratic + log_det + kZ * kLog2Pi);
}

// The step's mode probabilities from c̄ and the models' log-likelihoods: softmax(log c̄ + ℓ).
inline void mode_probabilities(const double* clamped, const double* log_likelihood, int64_t r, double* prob) {
  double a[kMaxModels], top = -INFINITY;
  for (int64_t j = 0; j < r; ++j) a[j] = std::log(clamped[j]) + log_likelihood[j], top = a[j] > top ? a[j] : top;
  double total = 0;
  for (int64_t j = 0; j < r; ++j) total += std::exp(a[j] - top);
  const double log_total = top + std::log(total);
  for (int64_t j = 0; j < r; ++j) prob[j] = std::exp(a[j] - log_total);
}

inline int64_t part_begin(const KbRecursion& a, int64_t part) { return a.n * part / a.parts; }

// Whether the track starts at step t (index s): no state before it.
inline bool starts(const KbRecursion& a, int64_t s, int64_t t) { return a.is_init[s] || (t == 0 && !a.has_carry); }

void forward_part(void* context, int64_t part) {
  const KbRecursion& a = *static_cast<const KbRecursion*>(context);
  const int64_t r = a.n_models, T = a.steps;
  int64_t failed = 0;
  Modes post;
  Mixture mix;
  for (int64_t n = part_begin(a, part); n < part_begin(a, part + 1); ++n) {
    if (a.has_carry) load_modes(post, r, a.carry_prob + r * n, a.carry_state + r * kD * n, a.carry_cov + r * kD * kD * n);
    for (int64_t t = 0; t < T; ++t) {
      const int64_t s = n * T + t;  // the (track, step) index
      double* c_bar = a.c_bar + r * s;
      double* prior_x = a.prior_state + r * kD * s;
      double* prior_P = a.prior_cov + r * kD * kD * s;
      double clamped[kMaxModels];
      if (starts(a, s, t)) {
        for (int64_t j = 0; j < r; ++j) {
          c_bar[j] = a.initial_probabilities[j];
          clamped[j] = clamp_tiny(c_bar[j]);
          for (int d = 0; d < kD; ++d) prior_x[kD * j + d] = a.init_state[kD * s + d];
          for (int e = 0; e < kD * kD; ++e) prior_P[kD * kD * j + e] = a.init_cov[kD * kD * s + e];
        }
      } else {
        mix_means(post, r, a.transition, mix);
        for (int64_t j = 0; j < r; ++j) {
          double P0[kD * kD];
          mixed_covariance(post, r, mix, j, P0);
          const int64_t model = s * r + j;
          predict(a.F + kD * kD * model, a.Q + kD * kD * model, mix.x0[j], P0, prior_x + kD * j, prior_P + kD * kD * j);
          c_bar[j] = mix.c_bar[j], clamped[j] = mix.clamped[j];
        }
      }
      double* prob = a.prob + r * s;
      double* x = a.state + r * kD * s;
      double* P = a.cov + r * kD * kD * s;
      for (int64_t e = 0; e < r * kD; ++e) x[e] = prior_x[e];
      for (int64_t e = 0; e < r * kD * kD; ++e) P[e] = prior_P[e];
      if (a.valid[s]) {
        double log_likelihood[kMaxModels];
        for (int64_t j = 0; j < r; ++j) {
          log_likelihood[j] = update(a.z + kZ * s, a.R + kZ * kZ * s, x + kD * j, P + kD * kD * j);
          failed += std::isnan(log_likelihood[j]);
        }
        mode_probabilities(clamped, log_likelihood, r, prob);
      } else {
        for (int64_t j = 0; j < r; ++j) prob[j] = c_bar[j];
      }
      load_modes(post, r, prob, x, P);
    }
  }
  a.failed_parts[part] = failed;
}

// ---- adjoints ----

// The update's adjoint: from the gradients of x⁺ (gx), the symmetric part of P⁺'s (G) and of
// ℓ (g_ll), those of the prior x (added to gx_prior), P (gP_prior, not symmetrised) and of
// the fused z and R (added to gz, gR). With A = P Hᵀ, S = H P Hᵀ + R, K = A S⁻¹, α = S⁻¹ν:
// x⁺ = x + Aα, P⁺ = P − A S⁻¹ Aᵀ, ℓ = −½ νᵀα − ½ log|S| + const.
inline void update_backward(const double* z, const double* R, const double* x, const double* P, const double* gx,
                            const double* G, double g_ll, double* gx_prior, double* gP_prior, double* gz, double* gR) {
  double S[kZ * kZ], L[kZ * kZ], Si[kZ * kZ], Linv[kZ * kZ], nu[kZ], alpha[kZ], K[kD * kZ];
  for (int i = 0; i < kZ; ++i) {
    nu[i] = z[i] - x[i];
    for (int k = 0; k < kZ; ++k) S[kZ * i + k] = P[kD * i + k] + R[kZ * i + k];
  }
  cholesky4(S, L);  // factored in the forward
  for (int i = 0; i < kZ * kZ; ++i) Linv[i] = (i % (kZ + 1)) == 0 ? 1.0 : 0.0;
  forward_solve(L, Linv, kZ);
  for (int i = 0; i < kZ; ++i)
    for (int k = 0; k < kZ; ++k) {
      double s = 0;
      for (int m = 0; m < kZ; ++m) s += Linv[kZ * m + i] * Linv[kZ * m + k];  // S⁻¹ = L⁻ᵀ L⁻¹
      Si[kZ * i + k] = s;
    }
  for (int i = 0; i < kZ; ++i) {
    double s = 0;
    for (int k = 0; k < kZ; ++k) s += Si[kZ * i + k] * nu[k];
    alpha[i] = s;
  }
  for (int a = 0; a < kD; ++a)
    for (int k = 0; k < kZ; ++k) {
      double s = 0;
      for (int m = 0; m < kZ; ++m) s += P[kD * a + m] * Si[kZ * m + k];
      K[kZ * a + k] = s;
    }
  double gamma[kZ], g_nu[kZ], GK[kD * kZ], gS[kZ * kZ];
  for (int k = 0; k < kZ; ++k) {
    double s = 0;
    for (int a = 0; a < kD; ++a) s += K[kZ * a + k] * gx[a];
    gamma[k] = s;  // Kᵀ gx
    g_nu[k] = s - g_ll * alpha[k];
  }
  for (int a = 0; a < kD; ++a)
    for (int k = 0; k < kZ; ++k) {
      double s = 0;
      for (int b = 0; b < kD; ++b) s += G[kD * a + b] * K[kZ * b + k];
      GK[kZ * a + k] = s;
    }
  for (int i = 0; i < kZ; ++i)
    for (int k = 0; k < kZ; ++k) {
      double s = 0;
      for (int a = 0; a < kD; ++a) s += K[kZ * a + i] * GK[kZ * a + k];  // Kᵀ G K
      gS[kZ * i + k] = s - gamma[i] * alpha[k] + 0.5 * g_ll * (alpha[i] * alpha[k] - Si[kZ * i + k]);
    }
  for (int i = 0; i < kZ; ++i)
    for (int k = i; k < kZ; ++k) gS[kZ * i + k] = gS[kZ * k + i] = 0.5 * (gS[kZ * i + k] + gS[kZ * k + i]);
  for (int a = 0; a < kD; ++a) {
    gx_prior[a] += gx[a] - (a < kZ ? g_nu[a] : 0.0);
    for (int b = 0; b < kD; ++b) {
      double g = G[kD * a + b];
      if (b < kZ) g += gx[a] * alpha[b] - 2 * GK[kZ * a + b];  // A = P Hᵀ: P's first four columns
      if (a < kZ && b < kZ) g += gS[kZ * a + b];
      gP_prior[kD * a + b] += g;
    }
  }
  for (int i = 0; i < kZ; ++i) {
    gz[i] += g_nu[i];
    for (int k = 0; k < kZ; ++k) gR[kZ * i + k] += gS[kZ * i + k];
  }
}

// The prediction's adjoint: G = sym(gP) is Q's gradient; x0's is Fᵀ gx, P0's Fᵀ G F; and, where
// asked (gF not null), F's: gx x0ᵀ + 2 G F P0 (G and P0 symmetric).
inline void predict_F_backward(const double* F, const double* x0, const double* P0, const double* gx, const double* G,
                               double* gF) {
  double FP0[kD * kD];
  product<false, false>(F, P0, FP0);
  for (int a = 0; a < kD; ++a)
    for (int b = 0; b < kD; ++b) {
      double s = 0;
      for (int k = 0; k < kD; ++k) s += G[kD * a + k] * FP0[kD * k + b];
      gF[kD * a + b] = gx[a] * x0[b] + 2 * s;
    }
}

inline void predict_backward(const double* F, const double* gx, const double* G, double* gx0, double* gP0) {
  double GF[kD * kD];
  apply<true>(F, gx, gx0);
  product<false, false>(G, F, GF);
  product<true, false>(F, GF, gP0);
}

// The mixing's adjoint: from the gradients of x0_j, P0_j (symmetric) and c̄_j, those of the
// previous posterior (written to g) and of the Markov matrix (added to g_pi).
inline void mix_backward(const Modes& prev, int64_t r, const double* pi, const Mixture& m, const double gx0[][kD],
                         const double gP0[][kD * kD], const double* g_c_bar, Modes& g, double* g_pi) {
  clear(g, r);
  double g_w[kMaxModels][kMaxModels];
  for (int64_t j = 0; j < r; ++j) {
    const double* G = gP0[j];
    double spread[kMaxModels][kD], weighted[kD] = {0, 0, 0, 0, 0, 0};  // d_ij = x_i − x0_j, Σ_i w_ij d_ij
    for (int64_t i = 0; i < r; ++i)
      for (int d = 0; d < kD; ++d) spread[i][d] = prev.x[i][d] - m.x0[j][d], weighted[d] += m.w[i][j] * spread[i][d];
    double gx0_total[kD];  // x0_j also enters P0_j through the spreads
    for (int a = 0; a < kD; ++a) {
      double s = 0;
      for (int b = 0; b < kD; ++b) s += G[kD * a + b] * weighted[b];
      gx0_total[a] = gx0[j][a] - 2 * s;
    }
    for (int64_t i = 0; i < r; ++i) {
      const double w = m.w[i][j];
      double Gd[kD], inner = 0;
      for (int a = 0; a < kD; ++a) {
        double s = 0;
        for (int b = 0; b < kD; ++b) s += G[kD * a + b] * spread[i][b];
        Gd[a] = s;
        inner += spread[i][a] * s + gx0_total[a] * prev.x[i][a];
      }
      for (int e = 0; e < kD * kD; ++e) inner += G[e] * prev.P[i][e], g.P[i][e] += w * G[e];
      g_w[i][j] = inner;
      for (int a = 0; a < kD; ++a) g.x[i][a] += w * (2 * Gd[a] + gx0_total[a]);
    }
  }
  for (int64_t j = 0; j < r; ++j) {
    double g_clamped = 0;
    for (int64_t i = 0; i < r; ++i) {
      g_pi[r * i + j] += g_w[i][j] * prev.prob[i] / m.clamped[j];
      g.prob[i] += g_w[i][j] * pi[r * i + j] / m.clamped[j];
      g_clamped -= g_w[i][j] * m.w[i][j] / m.clamped[j];
    }
    const double g_c = g_c_bar[j] + (m.c_bar[j] >= DBL_MIN ? g_clamped : 0.0);
    for (int64_t i = 0; i < r; ++i) {
      g.prob[i] += pi[r * i + j] * g_c;
      g_pi[r * i + j] += prev.prob[i] * g_c;
    }
  }
}

inline void add(double* to, const double* from, int64_t count) {
  if (from)
    for (int64_t e = 0; e < count; ++e) to[e] += from[e];
}

void backward_part(void* context, int64_t part) {
  const KbRecursion& a = *static_cast<const KbRecursion*>(context);
  const int64_t r = a.n_models, T = a.steps;
  double* g_pi = a.grad_transition_parts + r * r * part;
  double* g_init_prob = a.grad_initial_parts + r * part;
  Modes g, prev;   // the gradient reaching step t's posterior; step t − 1's posterior
  Mixture mix;
  for (int64_t n = part_begin(a, part); n < part_begin(a, part + 1); ++n) {
    clear(g, r);
    for (int64_t t = T - 1; t >= 0; --t) {
      const int64_t s = n * T + t;
      for (int64_t j = 0; j < r; ++j) {
        if (a.grad_prob) g.prob[j] += a.grad_prob[r * s + j];
        add(g.x[j], a.grad_state ? a.grad_state + kD * (r * s + j) : nullptr, kD);
        add(g.P[j], a.grad_cov ? a.grad_cov + kD * kD * (r * s + j) : nullptr, kD * kD);
      }
      const double* c_bar = a.c_bar + r * s;
      const double* prior_x = a.prior_state + r * kD * s;
      const double* prior_P = a.prior_cov + r * kD * kD * s;
      double g_c_bar[kMaxModels], gx_prior[kMaxModels][kD], gP_prior[kMaxModels][kD * kD];
      for (int64_t j = 0; j < r; ++j) {
        g_c_bar[j] = a.grad_c_bar ? a.grad_c_bar[r * s + j] : 0.0;
        for (int d = 0; d < kD; ++d) gx_prior[j][d] = a.grad_prior_state ? a.grad_prior_state[kD * (r * s + j) + d] : 0.0;
        for (int e = 0; e < kD * kD; ++e) gP_prior[j][e] = a.grad_prior_cov ? a.grad_prior_cov[kD * kD * (r * s + j) + e] : 0.0;
      }
      if (a.valid[s]) {
        const double* prob = a.prob + r * s;
        double dot = 0;
        for (int64_t j = 0; j < r; ++j) dot += prob[j] * g.prob[j];
        for (int64_t j = 0; j < r; ++j) {
          const double g_logit = prob[j] * (g.prob[j] - dot);  // the softmax's adjoint
          if (c_bar[j] >= DBL_MIN) g_c_bar[j] += g_logit / c_bar[j];
          double G[kD * kD];
          for (int e = 0; e < kD * kD; ++e) G[e] = g.P[j][e];
          symmetrise(G);
          update_backward(a.z + kZ * s, a.R + kZ * kZ * s, prior_x + kD * j, prior_P + kD * kD * j, g.x[j], G, g_logit,
                          gx_prior[j], gP_prior[j], a.grad_z + kZ * s, a.grad_R + kZ * kZ * s);
        }
      } else {
        for (int64_t j = 0; j < r; ++j) {
          g_c_bar[j] += g.prob[j];
          add(gx_prior[j], g.x[j], kD);
          add(gP_prior[j], g.P[j], kD * kD);
        }
      }
      for (int64_t j = 0; j < r; ++j) symmetrise(gP_prior[j]);
      if (starts(a, s, t)) {  // nothing reaches step t − 1
        for (int64_t j = 0; j < r; ++j) {
          g_init_prob[j] += g_c_bar[j];
          add(a.grad_init_state + kD * s, gx_prior[j], kD);
          add(a.grad_init_cov + kD * kD * s, gP_prior[j], kD * kD);
        }
        clear(g, r);
        continue;
      }
      if (t > 0) load_modes(prev, r, a.prob + r * (s - 1), a.state + r * kD * (s - 1), a.cov + r * kD * kD * (s - 1));
      else load_modes(prev, r, a.carry_prob + r * n, a.carry_state + r * kD * n, a.carry_cov + r * kD * kD * n);
      mix_means(prev, r, a.transition, mix);
      double gx0[kMaxModels][kD], gP0[kMaxModels][kD * kD];
      for (int64_t j = 0; j < r; ++j) {
        const int64_t model = s * r + j;
        for (int e = 0; e < kD * kD; ++e) a.grad_Q[kD * kD * model + e] = gP_prior[j][e];
        if (a.grad_F) {
          double P0[kD * kD];
          mixed_covariance(prev, r, mix, j, P0);
          predict_F_backward(a.F + kD * kD * model, mix.x0[j], P0, gx_prior[j], gP_prior[j], a.grad_F + kD * kD * model);
        }
        predict_backward(a.F + kD * kD * model, gx_prior[j], gP_prior[j], gx0[j], gP0[j]);
      }
      // Step t − 1's posterior gradient (its output gradients are added at its turn); what g
      // held is spent (gx0, gP0, g_c_bar came from it).
      mix_backward(prev, r, a.transition, mix, gx0, gP0, g_c_bar, g, g_pi);
    }
    if (a.has_carry) {
      for (int64_t j = 0; j < r; ++j) {
        a.grad_carry_prob[r * n + j] = g.prob[j];
        for (int d = 0; d < kD; ++d) a.grad_carry_state[kD * (r * n + j) + d] = g.x[j][d];
        for (int e = 0; e < kD * kD; ++e) a.grad_carry_cov[kD * kD * (r * n + j) + e] = g.P[j][e];
      }
    }
  }
}

}  // namespace

// The parts read the arguments only (they write through its pointers).
void kb_imm_recursion(const KbRecursion& a) { kb_parallel(a.parts, forward_part, const_cast<KbRecursion*>(&a)); }

void kb_imm_recursion_backward(const KbRecursion& a) { kb_parallel(a.parts, backward_part, const_cast<KbRecursion*>(&a)); }
