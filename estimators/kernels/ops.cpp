// The kernels as PyTorch operators (namespace kalmanbench), registered with TORCH_LIBRARY:
// every tensor is checked here (device, dtype, shape, contiguity) before a kernel sees a
// pointer, float32/float64 is chosen here, threads come from torch's intra-op pool
// (kb_parallel), and a C++ exception (a failed allocation included) reaches Python as a
// RuntimeError. Their fake (meta) implementations and KalmanNet's autograd formula are
// registered in estimators/native.py and estimators/native_kalmannet.py.
//
//   kalmanbench::filter_step       one Kalman filter step (one model) or IMM step
//   kalmanbench::filter_sequence   the same over [T, N] time-major sequences, in one call
//   kalmanbench::imm_recursion     the IMM's (or a KF's: one mode) recursion over [N, T] sequences
//   kalmanbench::imm_recursion_backward its adjoint: the gradients of its inputs (F's where asked)
//   kalmanbench::kalmannet         KalmanNet's recurrence over [N, T] sequences
//   kalmanbench::kalmannet_train   the same, recording the training tape (functional)
//   kalmanbench::kalmannet_backward the adjoint recurrence: every weight's gradient
//   kalmanbench::release_memory    frees the idle memory kept for large outputs (the pool)
//   kalmanbench::poison_memory     fills every uninitialised output and scratch with NaN (a debugging switch)
//   kalmanbench::tape_shape        the training tape's shape
//   kalmanbench::parallel_threads  how many threads the kernels' parallel loop uses (a check)

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/mm.h>
#include <ATen/ops/ones.h>
#include <ATen/ops/sum.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <mutex>
#include <numeric>
#include <set>
#include <thread>
#include <chrono>
#include <utility>
#include <string>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "kernels.h"

void kb_parallel(int64_t parts, void (*task)(void*, int64_t), void* context) {
  at::parallel_for(0, parts, 1, [&](int64_t begin, int64_t end) {
    for (int64_t part = begin; part < end; ++part) task(context, part);
  });
}

namespace {

using at::Tensor;
using Shape = std::vector<int64_t>;

std::string shape_text(c10::IntArrayRef shape) {
  std::string text = "[";
  for (size_t i = 0; i < shape.size(); ++i) text += (i ? ", " : "") + std::to_string(shape[i]);
  return text + "]";
}

// What every kernel argument must be: a contiguous CPU tensor of `dtype` and `shape`.
const Tensor& check(const Tensor& t, const char* op, const char* name, at::ScalarType dtype, const Shape& shape) {
  TORCH_CHECK(t.device().is_cpu(), "kalmanbench::", op, ": ", name, " must be on the CPU, got ", t.device());
  TORCH_CHECK(t.scalar_type() == dtype, "kalmanbench::", op, ": ", name, " must be ", dtype, ", got ", t.scalar_type());
  TORCH_CHECK(t.sizes() == c10::IntArrayRef(shape), "kalmanbench::", op, ": ", name, " must have shape ", shape_text(shape),
              ", got ", shape_text(t.sizes()));
  TORCH_CHECK(t.is_contiguous(), "kalmanbench::", op, ": ", name, " must be contiguous");
  return t;
}

const void* pointer(const std::optional<Tensor>& t) { return t.has_value() ? t->data_ptr() : nullptr; }
const uint8_t* bytes(const Tensor& t) { return static_cast<const uint8_t*>(t.data_ptr()); }

at::ScalarType float_dtype(const Tensor& t, const char* op, const char* name) {
  TORCH_CHECK(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, "kalmanbench::", op, ": ", name,
              " must be float32 or float64, got ", t.scalar_type());
  return t.scalar_type();
}

// Large outputs' memory, reused across calls: KalmanNet's training tape (~160 MB in float32
// for batch 256, T = 100, one point per step) and the kernels' outputs: a sequence's (GBs for
// 100k tracks) and a step's (116 MB for the IMM at 100k tracks, every step of a tracking
// pipeline's scan by scan, malloc mapping the largest afresh each time). First-touching fresh
// memory costs page faults and the kernel zeroing each page: ~0.2 ms per MB measured, a third
// of KalmanNet's backward, and more than the filter writing a sequence's outputs (on a VM up
// to 5x, varying from call to call). A pooled tensor is an
// ordinary tensor whose deleter hands its memory back here; the kKept largest idle buffers are
// kept for the next call (release_memory frees them). On Linux they are asked for 2 MB pages:
// fewer faults, and the tape's rows, a whole sequence apart, miss the TLB less.
struct MemoryPool {
  static constexpr size_t kKept = 24;  // a call's outputs (KalmanNet's 17, the IMM's 12), the tape and its deltas
  static constexpr size_t kHugePage = size_t(2) << 20;
  static constexpr size_t kPooled = kHugePage;  // smaller blocks: the malloc heap reuses them
  std::mutex mutex;
  std::vector<std::pair<void*, size_t>> idle;  // (memory, bytes), at most kKept

  static MemoryPool& get() {
    static MemoryPool* pool = new MemoryPool;  // never destroyed: a tensor may outlive static destructors
    return *pool;
  }
  // Memory for `bytes` (the smallest idle buffer that holds it and is not twice as large, so a
  // small request does not hold a large buffer, else fresh), and its size.
  std::pair<void*, size_t> take(size_t bytes) {
    {
      std::lock_guard<std::mutex> lock(mutex);
      auto best = idle.end();
      for (auto it = idle.begin(); it != idle.end(); ++it)
        if (it->second >= bytes && it->second / 2 <= bytes && (best == idle.end() || it->second < best->second)) best = it;
      if (best != idle.end()) {
        const auto buffer = *best;
        idle.erase(best);
        return buffer;
      }
    }
    const size_t rounded = (bytes + kHugePage - 1) / kHugePage * kHugePage;
    void* memory = std::aligned_alloc(kHugePage, rounded);
    TORCH_CHECK(memory != nullptr, "kalmanbench: cannot allocate ", rounded >> 20, " MiB for a kernel's outputs");
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    madvise(memory, rounded, MADV_HUGEPAGE);
#endif
    return {memory, rounded};
  }
  // Keeps the kKept largest buffers.
  void give(void* memory, size_t bytes) {
    std::lock_guard<std::mutex> lock(mutex);
    idle.emplace_back(memory, bytes);
    std::sort(idle.begin(), idle.end(), [](const auto& a, const auto& b) { return a.second > b.second; });
    while (idle.size() > kKept) std::free(idle.back().first), idle.pop_back();
  }
  void release() {
    std::lock_guard<std::mutex> lock(mutex);
    for (auto& buffer : idle) std::free(buffer.first);
    idle.clear();
  }
};

// A debugging switch for reads of memory no kernel wrote (KALMANBENCH_POISON=1 in the
// environment, or kalmanbench::poison_memory): every uninitialised output, the pool's memory
// and a sequence's scratch are filled with 0xFF bytes before a kernel writes them (NaN in
// float32 and float64, 0xFF in a flag), so that a read before a write shows up as a NaN where
// the torch reference has a number. Off, memory comes as the allocator or the pool hands it over.
std::atomic<bool>& poison() {
  static std::atomic<bool> on{[] {
    const char* value = std::getenv("KALMANBENCH_POISON");
    return value != nullptr && std::string(value) != "" && std::string(value) != "0";
  }()};
  return on;
}

void poison_bytes(void* memory, size_t bytes) {
  if (poison().load(std::memory_order_relaxed)) std::memset(memory, 0xFF, bytes);
}

bool poison_memory(bool on) { return poison().exchange(on); }

// An uninitialised tensor, its memory from the pool where it is large enough to matter.
Tensor pooled_empty(const Shape& shape, const at::TensorOptions& options) {
  const size_t bytes = size_t(std::accumulate(shape.begin(), shape.end(), int64_t(1), std::multiplies<int64_t>())) *
                       c10::elementSize(c10::typeMetaToScalarType(options.dtype()));
  Tensor out;
  if (bytes < MemoryPool::kPooled) {
    out = at::empty(shape, options);
  } else {
    const auto [memory, held] = MemoryPool::get().take(bytes);
    out = at::from_blob(memory, shape, [held = held](void* p) { MemoryPool::get().give(p, held); }, options);
  }
  if (bytes > 0) poison_bytes(out.data_ptr(), bytes);
  return out;
}

// ---- filter_step, filter_sequence ----

// One KF or IMM step over every track, or (`sequence`) a whole one, T >= 0 steps: then the inputs
// are [N, T, ...] and the outputs time-major, [T, N, ...], so that step t's slice of each is
// contiguous and the step kernel runs on it unchanged, its state read from step t - 1's
// outputs. `keep` (a sequence's, one flag per output, empty for all) says which outputs are
// returned.
std::vector<Tensor> filter(const char* op, bool sequence, const std::vector<bool>& keep, const Tensor& z, const Tensor& R, const Tensor& mask, const Tensor& dt,
                           const Tensor& is_init, const std::optional<Tensor>& probabilities, const std::optional<Tensor>& state,
                           const std::optional<Tensor>& covariance, c10::IntArrayRef kinds, c10::ArrayRef<double> turn_rates,
                           const Tensor& noise_variances, const std::optional<Tensor>& transition,
                           const std::optional<Tensor>& initial_probabilities, double initial_acceleration_variance,
                           bool fallback) {
  const int64_t lead = sequence ? 1 : 0;
  const auto dtype = float_dtype(z, op, "z");
  TORCH_CHECK(z.dim() == 3 + lead, "kalmanbench::", op, ": z must be ", sequence ? "[N, T, P, 4]" : "[N, P, 4]", ", got ",
              shape_text(z.sizes()));
  const int64_t steps = sequence ? z.size(1) : 1;
  const int64_t n = z.size(0), points = z.size(lead + 1), r = int64_t(kinds.size());
  const bool imm = transition.has_value();
  TORCH_CHECK(r >= 1 && r <= kMaxModels, "kalmanbench::", op, ": 1 to ", kMaxModels, " models, got ", r);
  TORCH_CHECK(imm || r == 1, "kalmanbench::", op, ": a Kalman filter (no transition) takes one model, got ", r);
  TORCH_CHECK(int64_t(turn_rates.size()) == r, "kalmanbench::", op, ": ", r, " turn_rates expected, got ", turn_rates.size());
  TORCH_CHECK(imm == initial_probabilities.has_value(), "kalmanbench::", op, ": transition and initial_probabilities go together");
  auto with = [](Shape shape, std::initializer_list<int64_t> tail) { shape.insert(shape.end(), tail); return shape; };
  const Shape tracks = sequence ? Shape{n, steps} : Shape{n};  // the inputs' leading dims
  check(z, op, "z", dtype, with(tracks, {points, 4}));
  check(R, op, "R", dtype, with(tracks, {points, 4, 4}));
  check(mask, op, "mask", at::kBool, with(tracks, {points}));
  check(dt, op, "dt", dtype, tracks);
  check(is_init, op, "is_init", at::kBool, tracks);
  check(noise_variances, op, "noise_variances", at::kDouble, {r});
  const bool has_state = state.has_value();
  TORCH_CHECK(has_state == covariance.has_value() && (!imm || has_state == probabilities.has_value()),
              "kalmanbench::", op, ": the previous state comes whole (state, covariance", imm ? ", probabilities)" : ")",
              " or not at all");
  const Shape slots = imm ? Shape{n, r} : Shape{n};
  if (has_state) {
    check(*state, op, "state", dtype, with(slots, {6}));
    check(*covariance, op, "covariance", dtype, with(slots, {6, 6}));
    if (imm) check(*probabilities, op, "probabilities", dtype, {n, r});
  }
  if (imm) {
    check(*transition, op, "transition", at::kDouble, {r, r});
    check(*initial_probabilities, op, "initial_probabilities", at::kDouble, {r});
  }

  std::vector<KbModel> models(r);
  const double* noise = noise_variances.data_ptr<double>();
  for (int64_t j = 0; j < r; ++j) {
    TORCH_CHECK(kinds[j] >= kConstantVelocity && kinds[j] <= kConstantTurn, "kalmanbench::", op, ": unknown model kind ", kinds[j]);
    models[j] = KbModel{kinds[j], turn_rates[j], noise[j]};
  }
  enum { kPriorState, kPriorCov, kPostState, kPostCov, kResidual, kInnovationCov, kLogLikelihood, kUpdates, kPriorProb, kProb,
         kModelState, kModelCov, kOutputs };
  const int outputs = imm ? kOutputs : kPriorProb;
  TORCH_CHECK(keep.empty() || int64_t(keep.size()) == outputs, "kalmanbench::", op, ": keep has one flag per output (", outputs,
              "), got ", keep.size());
  // Outputs, and each one's elements per track and step. A sequence returns those it keeps
  // [T, N, ...] and the others with no steps.
  const auto options = z.options();
  std::vector<Tensor> out;
  std::vector<int64_t> per_track;
  auto kept = [&](size_t k) { return keep.empty() || keep[k]; };
  auto add = [&](const Shape& shape, at::ScalarType type = at::ScalarType::Undefined) {
    Shape full = sequence ? Shape{kept(out.size()) ? steps : 0, n} : Shape{n};
    full.insert(full.end(), shape.begin(), shape.end());
    const auto typed = options.dtype(type == at::ScalarType::Undefined ? dtype : type);
    out.push_back(pooled_empty(full, typed));
    per_track.push_back(std::accumulate(shape.begin(), shape.end(), int64_t(1), std::multiplies<int64_t>()));
  };
  add({6}), add({6, 6}), add({6}), add({6, 6}), add({points, 4}), add({points, 4, 4}), add({points});
  add({points}, at::kBool);
  if (imm) add({r}), add({r}), add({r, 6}), add({r, 6, 6});
  if (n == 0 || steps == 0) return out;

  const size_t item = dtype == at::kFloat ? 4 : 8;
  const bool single = dtype == at::kFloat;
  auto size_of = [&](int k) { return k == kUpdates ? size_t(1) : item; };
  // A sequence runs tile by tile (kSequenceTile tracks, tiles across threads). A tile's inputs,
  // contiguous in the [N, T, ...] inputs, are copied time-major into a buffer, and its T steps
  // run one after another on a scratch of one step's outputs (two for the state the next step
  // reads) that stays in cache; the kept ones are streamed from it into step t's slice of the
  // outputs, which are not read again here (no read for ownership of their lines, and the
  // scratch is not evicted). A single step runs all tracks at once straight into the outputs,
  // the kernel splitting them over threads.
  constexpr int64_t kSequenceTile = 256;
  const int64_t tile = sequence ? kSequenceTile : n, tiles = (n + tile - 1) / tile;
  const int state_out = imm ? kModelState : kPostState, cov_out = imm ? kModelCov : kPostCov;
  auto scratch_rows = [&](int k) { return (k == state_out || k == cov_out || (imm && k == kProb)) ? 2 : 1; };
  // The inputs' sizes per track and step (z, R, mask, dt, is_init), in bytes.
  const int64_t input_bytes[5] = {int64_t(points * 4 * item), int64_t(points * 16 * item), points, int64_t(item), 1};
  const Tensor* inputs[5] = {&z, &R, &mask, &dt, &is_init};
  auto round_up = [](auto bytes) { return (bytes + 63) / 64 * 64; };  // to a cache line
  auto aligned = [&](std::vector<char>& buffer, size_t bytes) {  // thread-local: holds an earlier call's bytes
    buffer.resize(bytes + 63);
    char* start = reinterpret_cast<char*>(round_up(reinterpret_cast<uintptr_t>(buffer.data())));
    poison_bytes(start, bytes);
    return start;
  };
  auto run_tile = [&](int64_t index) {
    const int64_t first = index * tile, count = std::min(tile, n - first);
    const char* step_input[5];  // step t's slice of each input, for the tile's tracks
    char* scratch[kOutputs];    // row 0 of each output's scratch (a sequence's)
    int64_t scratch_row[kOutputs];
    if (sequence) {
      thread_local std::vector<char> input_buffer, output_buffer;
      int64_t offset[5], total = 0;
      for (int i = 0; i < 5; ++i) offset[i] = total, total += round_up(steps * count * input_bytes[i]);
      char* base = aligned(input_buffer, size_t(total));
      for (int i = 0; i < 5; ++i) {
        const char* from = static_cast<const char*>(inputs[i]->data_ptr()) + first * steps * input_bytes[i];
        char* to = base + offset[i];
        for (int64_t track = 0; track < count; ++track)
          for (int64_t t = 0; t < steps; ++t)
            std::memcpy(to + (t * count + track) * input_bytes[i], from + (track * steps + t) * input_bytes[i], size_t(input_bytes[i]));
        step_input[i] = to;
      }
      int64_t out_offset[kOutputs];
      total = 0;
      for (int k = 0; k < outputs; ++k) {
        scratch_row[k] = round_up(count * per_track[k] * int64_t(size_of(k)));
        out_offset[k] = total, total += scratch_rows(k) * scratch_row[k];
      }
      char* scratch_base = aligned(output_buffer, size_t(total));
      for (int k = 0; k < outputs; ++k) scratch[k] = scratch_base + out_offset[k];
    } else {
      for (int i = 0; i < 5; ++i) step_input[i] = static_cast<const char*>(inputs[i]->data_ptr());
    }
    // Where the step kernel writes output k at step t: a sequence's scratch, else the output.
    auto output = [&](int k, int64_t t) -> void* {
      if (sequence) return scratch[k] + (t % scratch_rows(k)) * scratch_row[k];
      return out[k].data_ptr();
    };
    auto carried = [&](const std::optional<Tensor>& x, int64_t per) {
      return x.has_value() ? static_cast<const void*>(static_cast<const char*>(x->data_ptr()) + size_t(first * per) * item) : nullptr;
    };
    const int64_t slots = imm ? r : 1;
    for (int64_t t = 0; t < steps; ++t) {
      KbStep a{};
      a.n = count, a.points = points, a.has_state = has_state || t > 0, a.fallback = fallback, a.n_models = r;
      a.threads = sequence ? 1 : at::get_num_threads();
      a.initial_acceleration_variance = initial_acceleration_variance;
      a.models = models.data();
      a.transition = imm ? transition->data_ptr<double>() : nullptr;
      a.initial_probabilities = imm ? initial_probabilities->data_ptr<double>() : nullptr;
      auto input = [&](int i) { return static_cast<const void*>(step_input[i] + t * count * input_bytes[i]); };
      a.z = input(0), a.R = input(1), a.dt = input(3);
      a.mask = static_cast<const uint8_t*>(input(2)), a.is_init = static_cast<const uint8_t*>(input(4));
      if (t == 0) {
        a.prob_in = carried(probabilities, r), a.state_in = carried(state, slots * 6), a.cov_in = carried(covariance, slots * 36);
      } else {  // the previous step's outputs
        a.state_in = output(state_out, t - 1), a.cov_in = output(cov_out, t - 1);
        if (imm) a.prob_in = output(kProb, t - 1);
      }
      void* slice[kOutputs];
      for (int k = 0; k < outputs; ++k) slice[k] = output(k, t);
      a.prior_state = slice[kPriorState], a.prior_cov = slice[kPriorCov], a.post_state = slice[kPostState];
      a.post_cov = slice[kPostCov], a.residual = slice[kResidual], a.innovation_cov = slice[kInnovationCov];
      a.log_likelihood = slice[kLogLikelihood], a.updates = static_cast<uint8_t*>(slice[kUpdates]);
      if (imm) a.prior_prob = slice[kPriorProb], a.prob = slice[kProb], a.model_state = slice[kModelState], a.model_cov = slice[kModelCov];
      if (imm) single ? kb_imm_step_float32(a) : kb_imm_step_float64(a);
      else single ? kb_kalman_step_float32(a) : kb_kalman_step_float64(a);
      if (sequence)
        for (int k = 0; k < outputs; ++k)
          if (kept(k)) {
            const size_t size = size_of(k), track_bytes = size_t(per_track[k]) * size;
            kb_stream_copy(static_cast<char*>(out[k].data_ptr()) + size_t(t * n + first) * track_bytes, slice[k], size_t(count) * track_bytes);
          }
    }
    if (sequence) kb_stream_fence();  // before another thread (the caller) reads the streamed outputs
  };
  if (tiles == 1) {
    run_tile(0);
  } else {
    kb_parallel(tiles, [](void* context, int64_t index) { (*static_cast<decltype(run_tile)*>(context))(index); }, &run_tile);
  }
  return out;
}

std::vector<Tensor> filter_step(const Tensor& z, const Tensor& R, const Tensor& mask, const Tensor& dt, const Tensor& is_init,
                                const std::optional<Tensor>& probabilities, const std::optional<Tensor>& state,
                                const std::optional<Tensor>& covariance, c10::IntArrayRef kinds, c10::ArrayRef<double> turn_rates,
                                const Tensor& noise_variances, const std::optional<Tensor>& transition,
                                const std::optional<Tensor>& initial_probabilities, double initial_acceleration_variance,
                                bool fallback) {
  return filter("filter_step", false, {}, z, R, mask, dt, is_init, probabilities, state, covariance, kinds, turn_rates, noise_variances,
                transition, initial_probabilities, initial_acceleration_variance, fallback);
}

std::vector<Tensor> filter_sequence(const Tensor& z, const Tensor& R, const Tensor& mask, const Tensor& dt, const Tensor& is_init,
                                    const std::optional<Tensor>& probabilities, const std::optional<Tensor>& state,
                                    const std::optional<Tensor>& covariance, c10::IntArrayRef kinds,
                                    c10::ArrayRef<double> turn_rates, const Tensor& noise_variances,
                                    const std::optional<Tensor>& transition, const std::optional<Tensor>& initial_probabilities,
                                    double initial_acceleration_variance, bool fallback, const c10::List<bool>& keep_list) {
  const std::vector<bool> keep(keep_list.begin(), keep_list.end());
  return filter("filter_sequence", true, keep, z, R, mask, dt, is_init, probabilities, state, covariance, kinds, turn_rates,
                noise_variances, transition, initial_probabilities, initial_acceleration_variance, fallback);
}

// ---- KalmanNet ----

// The network's shape, read from the weights (checked against each other).
struct NetworkShape {
  int64_t in_mult, fc2_hidden;
};

NetworkShape check_weights(const char* op, at::TensorList weights, at::ScalarType dtype) {
  TORCH_CHECK(int64_t(weights.size()) == kWeights, "kalmanbench::", op, ": ", int(kWeights), " weights expected, got ", weights.size());
  TORCH_CHECK(weights[kFc5W].dim() == 2 && weights[kFc2HiddenW].dim() == 2, "kalmanbench::", op, ": FC5's and FC2's weights must be matrices");
  const int64_t wide = weights[kFc5W].size(0), in_mult = wide / 6, hidden = weights[kFc2HiddenW].size(0);
  TORCH_CHECK(wide % 6 == 0 && in_mult >= 1, "kalmanbench::", op, ": FC5's output width must be a multiple of 6, got ", wide);
  const int64_t s_in = 16 + 8 * in_mult;
  const Shape shapes[kWeights] = {
      {wide, 6}, {wide}, {108, wide}, {108, 36}, {108}, {108}, {wide, 6}, {wide},
      {108, 36 + wide}, {108, 36}, {108}, {108}, {16, 36}, {16}, {8 * in_mult, 8}, {8 * in_mult},
      {48, s_in}, {48, 16}, {48}, {48}, {hidden, 52}, {hidden}, {hidden, 24}, {24},
      {36, 40}, {36}, {36, 72}, {36}};
  for (int i = 0; i < kWeights; ++i) check(weights[i], op, ("weights[" + std::to_string(i) + "]").c_str(), dtype, shapes[i]);
  return {in_mult, hidden};
}

std::vector<int64_t> tape_offsets(int64_t in_mult) {
  std::vector<int64_t> offsets(kTapeFields + 1, 0);
  for (int field = 0; field < kTapeFields; ++field) offsets[field + 1] = offsets[field] + kb_tape_rows(field, in_mult);
  return offsets;
}

// Tracks padded to whole blocks of the kernels' own vectors. Every column of the tape then
// belongs to one block, which writes all its lanes (zero in the padding), so the weight
// gradients' products over all columns never read memory no kernel wrote. (Padding to a
// wider vector than the build's left columns unwritten: on a CPU without AVX-512 they held
// whatever a previous call left in the pooled memory, and the gradients went non-finite.)
int64_t padded_tracks(int64_t n, at::ScalarType dtype) {
  const int64_t lanes = kb_kalmannet_lanes(dtype == at::kDouble);
  return (n + lanes - 1) / lanes * lanes;
}


// The inputs every KalmanNet operator shares, checked, into `a`.
struct Sequence {
  int64_t n, steps, points;
  at::ScalarType dtype;
};

Sequence check_sequence(const char* op, KbKalmanNet& a, at::TensorList weights, const Tensor& z, const Tensor& updates,
                        const Tensor& transition, const Tensor& is_init, const std::optional<Tensor>& state_scale) {
  const auto dtype = float_dtype(z, op, "z");
  TORCH_CHECK(z.dim() == 4, "kalmanbench::", op, ": z must be [N, T, P, 4], got ", shape_text(z.sizes()));
  const int64_t n = z.size(0), steps = z.size(1), points = z.size(2);
  const auto shape = check_weights(op, weights, dtype);
  check(z, op, "z", dtype, {n, steps, points, 4});
  check(updates, op, "updates", at::kBool, {n, steps, points});
  check(transition, op, "transition", dtype, {n, steps, 6, 6});
  check(is_init, op, "is_init", at::kBool, {n, steps});
  if (state_scale.has_value()) check(*state_scale, op, "state_scale", dtype, {6});
  a.n = n, a.steps = steps, a.points = points, a.threads = at::get_num_threads();
  a.in_mult = shape.in_mult, a.fc2_hidden = shape.fc2_hidden;
  for (int i = 0; i < kWeights; ++i) a.weights[i] = weights[i].data_ptr();
  a.z = z.data_ptr(), a.updates = bytes(updates), a.transition = transition.data_ptr(), a.is_init = bytes(is_init);
  a.state_scale = pointer(state_scale);
  return {n, steps, points, dtype};
}

// The forward's inputs beyond check_sequence's, and its outputs: prior_state, the 8 states,
// gain, residual (and with R, the implied covariances).
std::vector<Tensor> forward(const char* op, KbKalmanNet& a, const Sequence& s, const Tensor& initial_q, const Tensor& initial_sigma,
                            const Tensor& initial_s, const Tensor& init_state, at::TensorList state,
                            const std::optional<Tensor>& R, const std::optional<Tensor>& init_cov) {
  const auto [n, steps, points, dtype] = s;
  check(initial_q, op, "initial_q", dtype, {36});
  check(initial_sigma, op, "initial_sigma", dtype, {36});
  check(initial_s, op, "initial_s", dtype, {16});
  check(init_state, op, "init_state", dtype, {n, steps, 6});
  TORCH_CHECK(state.empty() || int64_t(state.size()) == kStates, "kalmanbench::", op, ": state is empty or has ", int(kStates),
              " tensors, got ", state.size());
  for (size_t k = 0; k < state.size(); ++k) check(state[k], op, ("state[" + std::to_string(k) + "]").c_str(), dtype, {n, kStateSizes[k]});
  TORCH_CHECK(R.has_value() == init_cov.has_value(), "kalmanbench::", op, ": R and init_cov go together");
  if (R.has_value()) {
    check(*R, op, "R", dtype, {n, steps, points, 4, 4});
    check(*init_cov, op, "init_cov", dtype, {n, steps, 6, 6});
  }
  a.initial_q = initial_q.data_ptr(), a.initial_sigma = initial_sigma.data_ptr(), a.initial_s = initial_s.data_ptr();
  a.init_state = init_state.data_ptr(), a.has_state = !state.empty();
  for (size_t k = 0; k < state.size(); ++k) a.state_in[k] = state[k].data_ptr();
  const auto options = init_state.options();
  auto empty = [&](Shape shape, at::ScalarType type = at::ScalarType::Undefined) {
    return pooled_empty(shape, options.dtype(type == at::ScalarType::Undefined ? dtype : type));
  };
  std::vector<Tensor> out = {empty({n, steps, 6})};
  for (int k = 0; k < kStates; ++k) out.push_back(empty({n, steps, kStateSizes[k]}));
  out.push_back(empty({n, steps, points, 6, 4}));
  out.push_back(empty({n, steps, points, 4}));
  a.prior_state = out[0].data_ptr();
  for (int k = 0; k < kStates; ++k) a.state_out[k] = out[1 + k].data_ptr();
  a.gain = out[1 + kStates].data_ptr(), a.residual = out[2 + kStates].data_ptr();
  a.covariances = R.has_value();
  if (a.covariances) {
    for (auto shape : {Shape{n, steps, 6, 6}, Shape{n, steps, 6, 6}, Shape{n, steps, points, 4, 4}, Shape{n, steps, points}})
      out.push_back(empty(shape));
    out.push_back(empty({n, steps}, at::kBool));
    out.push_back(empty({n, steps, points}, at::kBool));
    a.R = R->data_ptr(), a.init_cov = init_cov->data_ptr();
    a.prior_cov = out[11].data_ptr(), a.post_cov = out[12].data_ptr(), a.innovation_cov = out[13].data_ptr();
    a.log_likelihood = out[14].data_ptr();
    a.covariance_valid = static_cast<uint8_t*>(out[15].data_ptr()), a.innovation_valid = static_cast<uint8_t*>(out[16].data_ptr());
  }
  return out;
}

// ---- imm_recursion, imm_recursion_backward ----

// The recursion's inputs, checked: shapes from z [n, T, 4] and the transition matrix [r, r].
struct RecursionShape {
  int64_t n, steps, r;
  bool carry;
};

RecursionShape check_recursion(const char* op, KbRecursion& a, const Tensor& transition, const Tensor& initial_probabilities,
                               const Tensor& z, const Tensor& R, const Tensor& valid, const Tensor& is_init,
                               const Tensor& init_state, const Tensor& init_cov, const Tensor& F, const Tensor& Q,
                               const std::optional<Tensor>& carry_prob, const std::optional<Tensor>& carry_state,
                               const std::optional<Tensor>& carry_cov) {
  TORCH_CHECK(z.dim() == 3, "kalmanbench::", op, ": z must be [N, T, 4], got ", shape_text(z.sizes()));
  TORCH_CHECK(transition.dim() == 2, "kalmanbench::", op, ": transition must be [r, r], got ", shape_text(transition.sizes()));
  const int64_t n = z.size(0), steps = z.size(1), r = transition.size(0);
  TORCH_CHECK(r >= 1 && r <= kMaxModels, "kalmanbench::", op, ": 1 to ", kMaxModels, " models, got ", r);
  const auto f64 = at::kDouble;
  check(transition, op, "transition", f64, {r, r});
  check(initial_probabilities, op, "initial_probabilities", f64, {r});
  check(z, op, "z", f64, {n, steps, 4});
  check(R, op, "R", f64, {n, steps, 4, 4});
  check(valid, op, "valid", at::kBool, {n, steps});
  check(is_init, op, "is_init", at::kBool, {n, steps});
  check(init_state, op, "init_state", f64, {n, steps, 6});
  check(init_cov, op, "init_cov", f64, {n, steps, 6, 6});
  check(F, op, "F", f64, {n, steps, r, 6, 6});
  check(Q, op, "Q", f64, {n, steps, r, 6, 6});
  const bool carry = carry_prob.has_value();
  TORCH_CHECK(carry == carry_state.has_value() && carry == carry_cov.has_value(), "kalmanbench::", op,
              ": the carried state comes whole (carry_prob, carry_state, carry_cov) or not at all");
  if (carry) {
    check(*carry_prob, op, "carry_prob", f64, {n, r});
    check(*carry_state, op, "carry_state", f64, {n, r, 6});
    check(*carry_cov, op, "carry_cov", f64, {n, r, 6, 6});
    a.carry_prob = carry_prob->data_ptr<double>(), a.carry_state = carry_state->data_ptr<double>();
    a.carry_cov = carry_cov->data_ptr<double>();
  }
  a.n = n, a.steps = steps, a.n_models = r, a.has_carry = carry;
  a.parts = std::max<int64_t>(1, std::min<int64_t>(n, 4 * at::get_num_threads()));
  a.transition = transition.data_ptr<double>(), a.initial_probabilities = initial_probabilities.data_ptr<double>();
  a.z = z.data_ptr<double>(), a.R = R.data_ptr<double>(), a.valid = bytes(valid), a.is_init = bytes(is_init);
  a.init_state = init_state.data_ptr<double>(), a.init_cov = init_cov.data_ptr<double>();
  a.F = F.data_ptr<double>(), a.Q = Q.data_ptr<double>();
  return {n, steps, r, carry};
}

// c_bar [N, T, r], prior_state [N, T, r, 6], prior_cov [N, T, r, 6, 6], prob, state, cov (the
// same), and how many updates did not factor (int64 scalar: the caller raises).
std::vector<Tensor> imm_recursion(const Tensor& transition, const Tensor& initial_probabilities, const Tensor& z, const Tensor& R,
                                  const Tensor& valid, const Tensor& is_init, const Tensor& init_state, const Tensor& init_cov,
                                  const Tensor& F, const Tensor& Q, const std::optional<Tensor>& carry_prob,
                                  const std::optional<Tensor>& carry_state, const std::optional<Tensor>& carry_cov) {
  KbRecursion a{};
  const auto [n, steps, r, carry] = check_recursion("imm_recursion", a, transition, initial_probabilities, z, R, valid, is_init,
                                                    init_state, init_cov, F, Q, carry_prob, carry_state, carry_cov);
  const auto options = z.options();
  std::vector<Tensor> out = {pooled_empty({n, steps, r}, options), pooled_empty({n, steps, r, 6}, options),
                             pooled_empty({n, steps, r, 6, 6}, options), pooled_empty({n, steps, r}, options),
                             pooled_empty({n, steps, r, 6}, options), pooled_empty({n, steps, r, 6, 6}, options)};
  Tensor failed = at::zeros({a.parts}, options.dtype(at::kLong));
  a.c_bar = out[0].data_ptr<double>(), a.prior_state = out[1].data_ptr<double>(), a.prior_cov = out[2].data_ptr<double>();
  a.prob = out[3].data_ptr<double>(), a.state = out[4].data_ptr<double>(), a.cov = out[5].data_ptr<double>();
  a.failed_parts = failed.data_ptr<int64_t>();
  if (n > 0 && steps > 0) kb_imm_recursion(a);
  out.push_back(failed.sum());
  return out;
}

// The gradients of transition, initial_probabilities, z, R, init_state, init_cov, Q and (with a
// carry) carry_prob, carry_state, carry_cov, and last, with with_F, F's, from the forward's
// inputs, outputs and their gradients (None where zero).
std::vector<Tensor> imm_recursion_backward(
    const Tensor& transition, const Tensor& initial_probabilities, const Tensor& z, const Tensor& R, const Tensor& valid,
    const Tensor& is_init, const Tensor& init_state, const Tensor& init_cov, const Tensor& F, const Tensor& Q,
    const std::optional<Tensor>& carry_prob, const std::optional<Tensor>& carry_state, const std::optional<Tensor>& carry_cov,
    at::TensorList outputs, const c10::List<std::optional<Tensor>>& grads, bool with_F) {
  constexpr const char* op = "imm_recursion_backward";
  KbRecursion a{};
  const auto [n, steps, r, carry] = check_recursion(op, a, transition, initial_probabilities, z, R, valid, is_init, init_state,
                                                    init_cov, F, Q, carry_prob, carry_state, carry_cov);
  TORCH_CHECK(outputs.size() == 6 && grads.size() == 6, "kalmanbench::", op, ": 6 forward outputs and 6 gradients expected, got ",
              outputs.size(), " and ", grads.size());
  const char* names[6] = {"c_bar", "prior_state", "prior_cov", "prob", "state", "cov"};
  const Shape shapes[6] = {{n, steps, r}, {n, steps, r, 6}, {n, steps, r, 6, 6}, {n, steps, r}, {n, steps, r, 6}, {n, steps, r, 6, 6}};
  const double* forward[6];
  const double* grad[6];
  std::vector<Tensor> keep(6);
  for (int k = 0; k < 6; ++k) {
    forward[k] = check(outputs[k], op, names[k], at::kDouble, shapes[k]).data_ptr<double>();
    const std::optional<Tensor> g = grads.get(k);
    grad[k] = nullptr;
    if (g.has_value()) keep[k] = check(*g, op, (std::string("grad_") + names[k]).c_str(), at::kDouble, shapes[k]), grad[k] = keep[k].data_ptr<double>();
  }
  a.c_bar = const_cast<double*>(forward[0]), a.prior_state = const_cast<double*>(forward[1]);
  a.prior_cov = const_cast<double*>(forward[2]), a.prob = const_cast<double*>(forward[3]);
  a.state = const_cast<double*>(forward[4]), a.cov = const_cast<double*>(forward[5]);  // read only
  a.grad_c_bar = grad[0], a.grad_prior_state = grad[1], a.grad_prior_cov = grad[2], a.grad_prob = grad[3];
  a.grad_state = grad[4], a.grad_cov = grad[5];
  const auto options = z.options();
  Tensor transition_parts = at::zeros({a.parts, r, r}, options), initial_parts = at::zeros({a.parts, r}, options);
  std::vector<Tensor> out = {Tensor(), Tensor(), at::zeros({n, steps, 4}, options), at::zeros({n, steps, 4, 4}, options),
                             at::zeros({n, steps, 6}, options), at::zeros({n, steps, 6, 6}, options),
                             at::zeros({n, steps, r, 6, 6}, options)};
  if (carry) out.insert(out.end(), {at::zeros({n, r}, options), at::zeros({n, r, 6}, options), at::zeros({n, r, 6, 6}, options)});
  a.grad_transition_parts = transition_parts.data_ptr<double>(), a.grad_initial_parts = initial_parts.data_ptr<double>();
  a.grad_z = out[2].data_ptr<double>(), a.grad_R = out[3].data_ptr<double>(), a.grad_init_state = out[4].data_ptr<double>();
  a.grad_init_cov = out[5].data_ptr<double>(), a.grad_Q = out[6].data_ptr<double>();
  if (carry) a.grad_carry_prob = out[7].data_ptr<double>(), a.grad_carry_state = out[8].data_ptr<double>(), a.grad_carry_cov = out[9].data_ptr<double>();
  if (with_F) out.push_back(at::zeros({n, steps, r, 6, 6}, options)), a.grad_F = out.back().data_ptr<double>();
  if (n > 0 && steps > 0) kb_imm_recursion_backward(a);
  out[0] = transition_parts.sum(0), out[1] = initial_parts.sum(0);
  return out;
}

std::vector<Tensor> kalmannet(at::TensorList weights, const Tensor& initial_q, const Tensor& initial_sigma, const Tensor& initial_s,
                              const std::optional<Tensor>& state_scale, const Tensor& z, const Tensor& updates,
                              const Tensor& transition, const Tensor& is_init, const Tensor& init_state, at::TensorList state,
                              const std::optional<Tensor>& R, const std::optional<Tensor>& init_cov) {
  KbKalmanNet a{};
  const auto s = check_sequence("kalmannet", a, weights, z, updates, transition, is_init, state_scale);
  auto out = forward("kalmannet", a, s, initial_q, initial_sigma, initial_s, init_state, state, R, init_cov);
  if (s.n > 0 && s.steps > 0) s.dtype == at::kFloat ? kb_kalmannet_float32(a) : kb_kalmannet_float64(a);
  return out;
}

std::vector<Tensor> kalmannet_train(at::TensorList weights, const Tensor& initial_q, const Tensor& initial_sigma,
                                    const Tensor& initial_s, const std::optional<Tensor>& state_scale, const Tensor& z,
                                    const Tensor& updates, const Tensor& transition, const Tensor& is_init,
                                    const Tensor& init_state, at::TensorList state) {
  KbKalmanNet a{};
  const auto s = check_sequence("kalmannet_train", a, weights, z, updates, transition, is_init, state_scale);
  auto out = forward("kalmannet_train", a, s, initial_q, initial_sigma, initial_s, init_state, state, std::nullopt, std::nullopt);
  const auto offsets = tape_offsets(a.in_mult);
  a.n_pad = padded_tracks(s.n, s.dtype);
  Tensor tape = pooled_empty({offsets[kTapeD5], s.steps * s.points * a.n_pad}, at::TensorOptions().dtype(s.dtype));
  a.tape = tape.data_ptr(), a.tape_offsets = offsets.data();
  if (s.n > 0 && s.steps > 0) s.dtype == at::kFloat ? kb_kalmannet_float32(a) : kb_kalmannet_float64(a);
  out.push_back(tape);
  return out;
}

// Where each weight's gradient comes from: a delta field times an input field's rows
// (input < 0: a bias, the delta summed), or FC2's (accumulated by the kernel).
struct GradientSource {
  int delta, input, rows;  // rows 0: the whole field
};
constexpr GradientSource kFromFc2{-1, -1, 0};
constexpr GradientSource kGradients[kWeights] = {
    {kTapeD5, kTapeF4, 0}, {kTapeD5, -1, 0}, {kTapeDgiQ, kTapeA5, 0}, {kTapeDghQ, kTapeHq, 0}, {kTapeDgiQ, -1, 0}, {kTapeDghQ, -1, 0},
    {kTapeD6, kTapeF3, 0}, {kTapeD6, -1, 0}, {kTapeDgiSigma, kTapeSigmaIn, 0}, {kTapeDghSigma, kTapeHsigma, 0}, {kTapeDgiSigma, -1, 0},
    {kTapeDghSigma, -1, 0}, {kTapeD1, kTapeFc2In, 36}, {kTapeD1, -1, 0}, {kTapeD7, kTapeF12, 0}, {kTapeD7, -1, 0},
    {kTapeDgiS, kTapeSIn, 0}, {kTapeDghS, kTapeHs, 0}, {kTapeDgiS, -1, 0}, {kTapeDghS, -1, 0}, kFromFc2, kFromFc2, kFromFc2, kFromFc2,
    {kTapeD3, kTapeFc3In, 0}, {kTapeD3, -1, 0}, {kTapeD4, kTapeFc4In, 0}, {kTapeD4, -1, 0}};

// The gradients of the 28 weights (FC2's output weight in its given, transposed layout) from
// the forward's gain, residual and tape and the output gradients (None where zero); the
// layers' deltas go to a second pooled buffer, so the operator mutates nothing.
std::vector<Tensor> kalmannet_backward(at::TensorList weights, const std::optional<Tensor>& state_scale, const Tensor& z,
                                       const Tensor& updates, const Tensor& transition, const Tensor& is_init, bool has_state,
                                       const Tensor& gain, const Tensor& residual, const Tensor& tape,
                                       const std::optional<Tensor>& grad_prior, const std::optional<Tensor>& grad_gain,
                                       const std::optional<Tensor>& grad_residual,
                                       const c10::List<std::optional<Tensor>>& grad_state) {
  constexpr const char* op = "kalmannet_backward";
  KbKalmanNet a{};
  const auto s = check_sequence(op, a, weights, z, updates, transition, is_init, state_scale);
  const auto [n, steps, points, dtype] = s;
  const auto offsets = tape_offsets(a.in_mult);
  a.n_pad = padded_tracks(n, dtype);
  check(gain, op, "gain", dtype, {n, steps, points, 6, 4});
  check(residual, op, "residual", dtype, {n, steps, points, 4});
  const int64_t columns = steps * points * a.n_pad;
  check(tape, op, "tape", dtype, {offsets[kTapeD5], columns});
  const Tensor deltas = pooled_empty({offsets.back() - offsets[kTapeD5], columns}, at::TensorOptions().dtype(dtype));
  a.has_state = has_state, a.gain = gain.data_ptr(), a.residual = residual.data_ptr();
  a.tape = tape.data_ptr(), a.tape_deltas = deltas.data_ptr(), a.tape_offsets = offsets.data();
  if (grad_prior.has_value()) a.grad_prior = check(*grad_prior, op, "grad_prior", dtype, {n, steps, 6}).data_ptr();
  if (grad_gain.has_value()) a.grad_gain = check(*grad_gain, op, "grad_gain", dtype, {n, steps, points, 6, 4}).data_ptr();
  if (grad_residual.has_value()) a.grad_residual = check(*grad_residual, op, "grad_residual", dtype, {n, steps, points, 4}).data_ptr();
  TORCH_CHECK(grad_state.size() == size_t(kStates), "kalmanbench::", op, ": ", int(kStates), " state gradients (or None) expected, got ",
              grad_state.size());
  std::vector<Tensor> keep(kStates);  // the state gradients the kernel reads (the last measurement's gets none)
  for (int k = 0; k < kStates; ++k) {
    const std::optional<Tensor> g = grad_state.get(k);
    if (g.has_value() && k != kLastZ) {
      keep[k] = check(*g, op, ("grad_state[" + std::to_string(k) + "]").c_str(), dtype, {n, steps, kStateSizes[k]});
      a.grad_state[k] = keep[k].data_ptr();
    }
  }
  std::vector<Tensor> grads(kWeights);
  for (int i : {kFc2HiddenW, kFc2HiddenB, kFc2OutB}) grads[i] = pooled_empty(weights[i].sizes().vec(), z.options());
  Tensor out_weight = pooled_empty({weights[kFc2OutWT].size(1), weights[kFc2OutWT].size(0)}, z.options());  // torch's layout
  a.grad_fc2[0] = grads[kFc2HiddenW].data_ptr(), a.grad_fc2[1] = grads[kFc2HiddenB].data_ptr();
  a.grad_fc2[2] = out_weight.data_ptr(), a.grad_fc2[3] = grads[kFc2OutB].data_ptr();
  if (n == 0 || steps == 0) {
    for (auto& g : grads) g = g.defined() ? g.zero_() : g;
    out_weight.zero_();
  } else {
    dtype == at::kFloat ? kb_kalmannet_backward_float32(a) : kb_kalmannet_backward_float64(a);
  }
  grads[kFc2OutWT] = out_weight.t().contiguous();
  auto field = [&](int f, int rows) {
    rows = rows > 0 ? rows : int(offsets[f + 1] - offsets[f]);
    return f < kTapeD5 ? tape.narrow(0, offsets[f], rows) : deltas.narrow(0, offsets[f] - offsets[kTapeD5], rows);
  };
  for (int i = 0; i < kWeights; ++i) {
    const auto source = kGradients[i];
    if (source.delta < 0) continue;
    const Tensor delta = field(source.delta, 0);
    if (source.input < 0) {
      grads[i] = delta.sum(1);
    } else {  // delta Xᵀ, the factor with fewer rows first (MKL is faster that way round, measured)
      const Tensor input = field(source.input, source.rows);
      grads[i] = delta.size(0) <= input.size(0) ? at::mm(delta, input.t()) : at::mm(input, delta.t()).t().contiguous();
    }
  }
  return grads;
}

void release_memory() { MemoryPool::get().release(); }

// How many distinct threads kb_parallel runs `parts` parts on: the kernels' threading as
// built (ATen's parallel_for is inline OpenMP; without -fopenmp it is one thread).
int64_t parallel_threads(int64_t parts) {
  std::mutex mutex;
  std::set<std::thread::id> seen;
  struct Context { std::mutex* mutex; std::set<std::thread::id>* seen; } context{&mutex, &seen};
  kb_parallel(parts, [](void* raw, int64_t) {
    auto* c = static_cast<Context*>(raw);
    std::this_thread::sleep_for(std::chrono::milliseconds(20));  // long enough that no thread takes two parts
    std::lock_guard<std::mutex> lock(*c->mutex);
    c->seen->insert(std::this_thread::get_id());
  }, &context);
  return int64_t(seen.size());
}

// The training tape's shape [rows, columns] (for the fake implementation).
std::vector<int64_t> tape_shape(int64_t n, int64_t steps, int64_t points, int64_t in_mult, bool double_precision) {
  return {tape_offsets(in_mult)[kTapeD5], steps * points * padded_tracks(n, double_precision ? at::kDouble : at::kFloat)};
}

}  // namespace

TORCH_LIBRARY(kalmanbench, m) {
  m.def(
      "filter_step(Tensor z, Tensor R, Tensor mask, Tensor dt, Tensor is_init, Tensor? probabilities, Tensor? state, "
      "Tensor? covariance, int[] kinds, float[] turn_rates, Tensor noise_variances, Tensor? transition, "
      "Tensor? initial_probabilities, float initial_acceleration_variance, bool fallback) -> Tensor[]");
  m.def(
      "filter_sequence(Tensor z, Tensor R, Tensor mask, Tensor dt, Tensor is_init, Tensor? probabilities, Tensor? state, "
      "Tensor? covariance, int[] kinds, float[] turn_rates, Tensor noise_variances, Tensor? transition, "
      "Tensor? initial_probabilities, float initial_acceleration_variance, bool fallback, bool[] keep=[]) -> Tensor[]");
  m.def(
      "kalmannet(Tensor[] weights, Tensor initial_q, Tensor initial_sigma, Tensor initial_s, Tensor? state_scale, Tensor z, "
      "Tensor updates, Tensor transition, Tensor is_init, Tensor init_state, Tensor[] state, Tensor? R, Tensor? init_cov) "
      "-> Tensor[]");
  m.def(
      "kalmannet_train(Tensor[] weights, Tensor initial_q, Tensor initial_sigma, Tensor initial_s, Tensor? state_scale, "
      "Tensor z, Tensor updates, Tensor transition, Tensor is_init, Tensor init_state, Tensor[] state) -> Tensor[]");
  m.def(
      "kalmannet_backward(Tensor[] weights, Tensor? state_scale, Tensor z, Tensor updates, Tensor transition, "
      "Tensor is_init, bool has_state, Tensor gain, Tensor residual, Tensor tape, Tensor? grad_prior, "
      "Tensor? grad_gain, Tensor? grad_residual, Tensor?[] grad_state) -> Tensor[]");
  m.def(
      "imm_recursion(Tensor transition, Tensor initial_probabilities, Tensor z, Tensor R, Tensor valid, Tensor is_init, "
      "Tensor init_state, Tensor init_cov, Tensor F, Tensor Q, Tensor? carry_prob, Tensor? carry_state, Tensor? carry_cov) "
      "-> Tensor[]");
  m.def(
      "imm_recursion_backward(Tensor transition, Tensor initial_probabilities, Tensor z, Tensor R, Tensor valid, "
      "Tensor is_init, Tensor init_state, Tensor init_cov, Tensor F, Tensor Q, Tensor? carry_prob, Tensor? carry_state, "
      "Tensor? carry_cov, Tensor[] outputs, Tensor?[] grads, bool with_F) -> Tensor[]");
  m.def("release_memory() -> ()", &release_memory);
  m.def("poison_memory(bool on) -> bool", &poison_memory);
  m.def("tape_shape(int n, int steps, int points, int in_mult, bool double_precision) -> int[]", &tape_shape);
  m.def("parallel_threads(int parts) -> int", &parallel_threads);
}

TORCH_LIBRARY_IMPL(kalmanbench, CPU, m) {
  m.impl("filter_step", &filter_step);
  m.impl("filter_sequence", &filter_sequence);
  m.impl("imm_recursion", &imm_recursion);
  m.impl("imm_recursion_backward", &imm_recursion_backward);
  m.impl("kalmannet", &kalmannet);
  m.impl("kalmannet_train", &kalmannet_train);
  m.impl("kalmannet_backward", &kalmannet_backward);
}
