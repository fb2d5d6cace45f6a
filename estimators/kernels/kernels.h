// The kernels' boundary: the argument structs the operators in ops.cpp fill from checked
// tensors, and the entry points of filters.cpp, recursion.cpp, kalmannet.cpp and kalmannet_backward.cpp.
// Nothing here includes torch, so the kernels compile with any C++17 compiler (and are
// cross-compiled for aarch64 by the tests); only ops.cpp sees torch.
#pragma once

#include <cstddef>
#include <cstdint>

// ---- Kalman filter and IMM steps (filters.cpp) ----

constexpr int64_t kMaxModels = 8;  // IMM modes the step kernel holds in registers
enum Kind : int64_t { kConstantVelocity = 0, kConstantAcceleration = 1, kConstantTurn = 2 };

struct KbModel {
  int64_t kind;
  double turn_rate;
  double noise_variance;
};

// One step's arrays, all contiguous, tracks outermost. KF: state_in/cov_in are the previous
// posterior [n, 6], [n, 6, 6]. IMM: prob_in [n, r], state_in [n, r, 6], cov_in [n, r, 6, 6].
struct KbStep {
  int64_t n, points, has_state, fallback, n_models, threads;
  double initial_acceleration_variance;
  const KbModel* models;
  const double* transition;             // [r, r], row i -> column j
  const double* initial_probabilities;  // [r]
  const void *z, *R, *dt;
  const uint8_t *mask, *is_init;
  const void *prob_in, *state_in, *cov_in;
  void *prior_state, *prior_cov, *post_state, *post_cov, *residual, *innovation_cov, *log_likelihood;
  uint8_t* updates;
  void *prior_prob, *prob, *model_state, *model_cov;  // IMM only
  int64_t repaired;                                   // out: tracks recomputed in float64
};

void kb_kalman_step_float32(KbStep& a);
void kb_kalman_step_float64(KbStep& a);
void kb_imm_step_float32(KbStep& a);
void kb_imm_step_float64(KbStep& a);
// memcpy into memory that is read much later (a sequence's outputs, from the step's scratch):
// streaming stores where the CPU has them, so the target's lines are not read first and the
// scratch stays in cache. kb_stream_fence() before another thread reads the target.
void kb_stream_copy(void* to, const void* from, size_t bytes);
void kb_stream_fence();

// ---- The IMM's differentiable whole-sequence recursion (recursion.cpp) ----

// float64, contiguous, tracks outermost, s = track * steps + t. Inputs: transition [r, r],
// initial_probabilities [r], the fused measurement z [n, T, 4], R [n, T, 4, 4] and valid
// [n, T] (the step has a point), is_init [n, T], a track's start init_state [n, T, 6] and
// init_cov [n, T, 6, 6], F and Q [n, T, r, 6, 6], and (has_carry) the state carried in,
// carry_prob [n, r], carry_state [n, r, 6], carry_cov [n, r, 6, 6]. Forward outputs: c_bar,
// prob [n, T, r], prior_state, state [n, T, r, 6], prior_cov, cov [n, T, r, 6, 6];
// failed_parts[part] counts the updates whose S did not factor. The backward reads the
// inputs, the forward's outputs and their gradients (grad_*, null where zero) and writes the
// inputs' gradients: grad_transition_parts [parts, r, r] and grad_initial_parts [parts, r]
// (summed by the caller), grad_z, grad_R, grad_init_state, grad_init_cov, grad_Q and, where
// not null, grad_F (zeroed by the caller: only the steps that reach them are written) and,
// with a carry, grad_carry_*.
struct KbRecursion {
  int64_t n, steps, n_models, has_carry, parts;
  const double *transition, *initial_probabilities, *z, *R, *init_state, *init_cov, *F, *Q;
  const uint8_t *valid, *is_init;
  const double *carry_prob, *carry_state, *carry_cov;
  double *c_bar, *prior_state, *prior_cov, *prob, *state, *cov;
  int64_t* failed_parts;
  const double *grad_c_bar, *grad_prior_state, *grad_prior_cov, *grad_prob, *grad_state, *grad_cov;
  double *grad_transition_parts, *grad_initial_parts, *grad_z, *grad_R, *grad_init_state, *grad_init_cov, *grad_Q, *grad_F;
  double *grad_carry_prob, *grad_carry_state, *grad_carry_cov;
};

void kb_imm_recursion(const KbRecursion& a);
void kb_imm_recursion_backward(const KbRecursion& a);

// ---- KalmanNet (kalmannet.cpp, kalmannet_backward.cpp) ----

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
constexpr int kStateSizes[kStates] = {6, 36, 36, 16, 6, 6, 6, 4};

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
// layer's pre-activations into tape_deltas (the fields from kTapeD5 on, rows counted from
// offsets[kTapeD5]), zero where a point did not update; the forward's tape stays unchanged.
// The weight gradients are then products delta X^T over all columns (ops.cpp), except
// FC2's: its 2080 hidden values per update are recomputed in the backward and its
// gradients accumulated there (grad_fc2: hidden weight, hidden bias, output weight, output
// bias, torch layouts), which saves writing and reading two rows of 2080 per column.
enum KbTape : int {
  kTapeF4, kTapeF3, kTapeF12, kTapeNorms, kTapeA5, kTapeHq, kTapeGatesQ, kTapeSigmaIn, kTapeHsigma, kTapeGatesSigma,
  kTapeSIn, kTapeHs, kTapeGatesS, kTapeFc2In, kTapeFc3In, kTapeFc4In, kTapeHsigmaNew,
  kTapeD5, kTapeDgiQ, kTapeDghQ, kTapeD6, kTapeDgiSigma, kTapeDghSigma, kTapeD1, kTapeD7, kTapeDgiS, kTapeDghS,
  kTapeD2b, kTapeD3, kTapeD4, kTapeFields
};

// Rows of each tape field for a network whose FC5/FC6 widen 6 inputs to 6 * in_mult.
inline int64_t kb_tape_rows(int field, int64_t in_mult) {
  const int64_t wide = 6 * in_mult, s_width = 16 + 8 * in_mult;
  const int64_t rows[kTapeFields] = {
      6, 6, 8, 3, wide, 36, 144, 36 + wide, 36, 144, s_width, 16, 64, 52, 40, 72, 36,
      wide, 108, 108, wide, 108, 108, 16, 8 * in_mult, 48, 48, 24, 36, 36};
  return rows[field];
}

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
  void* tape;         // the forward's fields [offsets[kTapeD5], columns]
  void* tape_deltas;  // the backward's (kTapeD5 on), [offsets[kTapeFields] - offsets[kTapeD5], columns]
  int64_t n_pad;                // tracks padded to whole blocks
  const int64_t* tape_offsets;  // [kTapeFields + 1]
  const void* grad_state[kStates];
  const void *grad_prior, *grad_gain, *grad_residual;
  void* grad_fc2[4];
};

// The tracks of one SIMD block as built (one vector of float32 or float64 lanes): the tape pads
// each (step, point) to whole blocks of them, so that every column is written by a block.
int64_t kb_kalmannet_lanes(bool double_precision);
void kb_kalmannet_float32(const KbKalmanNet& a);
void kb_kalmannet_float64(const KbKalmanNet& a);
void kb_kalmannet_backward_float32(const KbKalmanNet& a);
void kb_kalmannet_backward_float64(const KbKalmanNet& a);

// ---- Threads ----

// Runs task(context, part) for every part in [0, parts), on torch's intra-op thread pool
// (defined in ops.cpp; the calling thread takes a share). Exceptions reach the caller.
void kb_parallel(int64_t parts, void (*task)(void* context, int64_t part), void* context);
