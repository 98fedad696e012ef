// 2-D convolutions (NHWC activations, HWIO weights) on oneDNN's primitives, exposed to XLA:CPU
// as FFI custom calls: forward with bias, backward data, backward weights with the bias
// gradient. goalnet_jax/onednn_conv.py compiles this file on first use against the headers and
// library of the PyPI wheels onednn-devel-cpu-gomp / onednn-cpu-gomp.
//
// Operands (dense, row-major, exactly these ranks; jax.vmap loops over calls,
// vmap_method="sequential"):
//   x   f32 or bf16 (N, H, W, C)
//   w   x's dtype (KH, KW, C/G, O)          JAX's HWIO, G groups of O/G outputs
//   b   f32 (O)
//   y   f32, or bf16 for bf16 inputs (N, OH, OW, O)
//   dy  x's dtype, shaped like y; dx f32 (or bf16 for bf16 inputs) shaped like x;
//   dw  f32 shaped like w; db f32 shaped like b.
// Products accumulate in float32; a bf16 y or dx is rounded once, at the end. Any other dtype
// or a shape that is not one convolution is refused with an error that names it.
//
// oneDNN picks the kernel for this CPU itself (AMX, AVX512-BF16, AVX-512, AVX2). Activations
// are passed as they are (format nhwc); weights go in oneDNN's preferred blocked layout, with a
// reorder from HWIO on every call (the weights change every training step). Primitives are
// cached per problem. One mutex serialises the calls, so that two convolutions XLA runs
// concurrently do not each start a team of OpenMP threads on the same cores.
//
// Reproducibility: how a primitive runs (its thread count, and float32 kernels for a large
// bf16 weight gradient) is a fixed rule of the problem and the CPU kind (Choose), never a
// timing, so two processes on one machine build the same primitives and sum in the same
// order. The thread count comes from Python with the problem (the process's CPUs, or
// $OMP_NUM_THREADS), not from whichever thread happens to call.

#include <omp.h>
#if defined(__x86_64__) || defined(__i386__)
#include <cpuid.h>
#endif

#include <cstdint>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

// The custom calls' attributes, decoded by name into one struct.
struct Attributes {
  int64_t stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right;
  int64_t dilation_h, dilation_w, groups, threads;
};

XLA_FFI_REGISTER_STRUCT_ATTR_DECODING(
    Attributes, ffi::StructMember<int64_t>("stride_h"), ffi::StructMember<int64_t>("stride_w"),
    ffi::StructMember<int64_t>("pad_top"), ffi::StructMember<int64_t>("pad_bottom"),
    ffi::StructMember<int64_t>("pad_left"), ffi::StructMember<int64_t>("pad_right"),
    ffi::StructMember<int64_t>("dilation_h"), ffi::StructMember<int64_t>("dilation_w"),
    ffi::StructMember<int64_t>("groups"), ffi::StructMember<int64_t>("threads"));

namespace {

using dims = dnnl::memory::dims;
using dt = dnnl::memory::data_type;
using tag = dnnl::memory::format_tag;

// What a convolution is.
struct Problem {
  int64_t n, h, w, c, o, kh, kw, oh, ow;
  int64_t stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right;
  int64_t dilation_h, dilation_w, groups;
  bool bf16;        // inputs (x, w, dy) in bfloat16
  bool bf16_out;    // y and dx in bfloat16 (else float32); dw and db are always float32
  int64_t threads;  // OpenMP threads for a large problem

  std::vector<int64_t> Key(int64_t kind) const {
    return {kind, n, h, w, c, o, kh, kw, oh, ow, stride_h, stride_w, pad_top, pad_bottom,
            pad_left, pad_right, dilation_h, dilation_w, groups, bf16, bf16_out, threads};
  }
  dt Input() const { return bf16 ? dt::bf16 : dt::f32; }
  dt Output() const { return bf16_out ? dt::bf16 : dt::f32; }
  dims Strides() const { return {stride_h, stride_w}; }
  dims Dilates() const { return {dilation_h - 1, dilation_w - 1}; }  // oneDNN: 0 = dense
  dims PadL() const { return {pad_top, pad_left}; }
  dims PadR() const { return {pad_bottom, pad_right}; }
  dnnl::memory::desc Activation(int64_t height, int64_t width, int64_t channels,
                                dt type) const {
    return dnnl::memory::desc({n, channels, height, width}, type, tag::nhwc);
  }
  dnnl::memory::desc Src(dt type) const { return Activation(h, w, c, type); }
  dnnl::memory::desc Dst(dt type) const { return Activation(oh, ow, o, type); }
  dnnl::memory::desc Bias() const { return dnnl::memory::desc({o}, dt::f32, tag::a); }
  // JAX's (KH, KW, C/G, O) as oneDNN's logical (G, O/G, C/G, KH, KW), or (O, C, KH, KW).
  dnnl::memory::desc UserWeights(dt type) const {
    const int64_t cg = c / groups, og = o / groups;
    if (groups == 1) {
      return dnnl::memory::desc({o, c, kh, kw}, type, dims{1, o, kw * c * o, c * o});
    }
    return dnnl::memory::desc({groups, og, cg, kh, kw}, type,
                              dims{og, 1, o, kw * cg * o, cg * o});
  }
  dnnl::memory::desc AnyWeights(dt type) const {
    const int64_t cg = c / groups, og = o / groups;
    if (groups == 1) return dnnl::memory::desc({o, c, kh, kw}, type, tag::any);
    return dnnl::memory::desc({groups, og, cg, kh, kw}, type, tag::any);
  }
};

int64_t Flops(const Problem& p) {
  return 2 * p.n * p.oh * p.ow * p.kh * p.kw * (p.c / p.groups) * p.o;
}

// How one primitive runs: its OpenMP threads (oneDNN splits the work for the thread count it
// is created with) and, for a bf16 weight gradient, whether it runs float32 kernels on float32
// copies of x and dy.
struct Variant {
  int threads;
  bool upconvert;
};

enum Kind : int64_t { kForward = 0, kBackwardData = 1, kBackwardWeights = 2 };

// Below this many FLOPs a problem runs on one thread: a team's start and barriers cost about
// what such work does (the timed choice this rule replaces picked either at random there).
constexpr int64_t kSmallFlops = int64_t{1} << 22;
// A bf16 weight gradient above this many FLOPs runs float32 kernels: oneDNN 3.2's bf16
// weight-gradient kernel on a team took 120-140 ms where one thread took 0.45 ms (6x8 64->64
// layers, AVX512-BF16 EPYC of 21 Dec 2026), and float32 kernels also sum in float32 throughout.
constexpr int64_t kUpconvertFlops = int64_t{1} << 26;

// The CPU's family as /proc/cpuinfo gives it (base family, plus the extended family where the
// base is 15), with whether its vendor is AMD; {0, false} off x86.
std::pair<unsigned, bool> CpuFamily() {
#if defined(__x86_64__) || defined(__i386__)
  unsigned eax, ebx, ecx, edx;
  if (!__get_cpuid(0, &eax, &ebx, &ecx, &edx)) return {0, false};
  const bool amd = ebx == 0x68747541 && edx == 0x69746e65 && ecx == 0x444d4163;  // AuthenticAMD
  if (!__get_cpuid(1, &eax, &ebx, &ecx, &edx)) return {0, amd};
  const unsigned base = (eax >> 8) & 0xf;
  return {base == 0xf ? base + ((eax >> 20) & 0xff) : base, amd};
#else
  return {0, false};
#endif
}

// The bf16 weight-gradient rule is per CPU kind measured. On AMD Zen 5 (family 26) oneDNN's
// bf16 weight-gradient kernels made the bf16 1/16 train step 1.11x the float32-kernel rule in
// fresh processes (benchmarks/results/avx512bf16_epyc_zen5/bf16_weight_gradient_kernels.txt),
// so every bf16 weight gradient stays on them there; every other CPU keeps kUpconvertFlops.
bool Bf16WeightGradientKernels() {
  static const bool zen5 = [] {
    const auto [family, amd] = CpuFamily();
    return amd && family == 26;
  }();
  return zen5;
}

Variant Choose(const Problem& p, Kind kind) {
  const int64_t flops = Flops(p);
  const int threads = flops < kSmallFlops ? 1 : static_cast<int>(p.threads);
  return {threads, kind == kBackwardWeights && p.bf16 && flops >= kUpconvertFlops &&
                       !Bf16WeightGradientKernels()};
}

// Sets the calling thread's OpenMP thread count for a scope, restored however it is left.
class ScopedThreads {
 public:
  explicit ScopedThreads(int threads) : previous_(omp_get_max_threads()) {
    omp_set_num_threads(threads);
  }
  ~ScopedThreads() { omp_set_num_threads(previous_); }
  ScopedThreads(const ScopedThreads&) = delete;
  ScopedThreads& operator=(const ScopedThreads&) = delete;

 private:
  int previous_;
};

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

// Every primitive gets its own scratchpad (below), instead of oneDNN's global one, which is
// tied to the thread that created the primitive: XLA runs a call on any of its threads.
const dnnl::primitive_attr& Attr() {
  static const dnnl::primitive_attr attr = [] {
    dnnl::primitive_attr a;
    a.set_scratchpad_mode(dnnl::scratchpad_mode::user);
    return a;
  }();
  return attr;
}

// A primitive's scratchpad, allocated once.
struct Scratchpad {
  std::vector<char> buffer;
  dnnl::memory memory;
  explicit Scratchpad(const dnnl::memory::desc& desc)
      : buffer(desc.get_size()), memory(desc, Engine(), buffer.data()) {}
};

std::mutex& Lock() {
  static std::mutex lock;
  return lock;
}

// A reorder and the buffer it writes, or nothing when the layouts already agree.
struct Reorder {
  std::unique_ptr<dnnl::reorder> primitive;
  std::unique_ptr<Scratchpad> scratchpad;
  dnnl::memory::desc from, to;
  std::vector<char> buffer;  // the result when Run is given no destination

  Reorder(const dnnl::memory::desc& from_desc, const dnnl::memory::desc& to_desc)
      : from(from_desc), to(to_desc) {
    if (from != to) {
      const dnnl::reorder::primitive_desc desc(Engine(), from, Engine(), to, Attr());
      primitive = std::make_unique<dnnl::reorder>(desc);
      scratchpad = std::make_unique<Scratchpad>(desc.scratchpad_desc());
    }
  }
  // Runs `from_data -> to_data`; without a reorder, returns `from_data` itself.
  void* Run(dnnl::stream& stream, void* from_data, void* to_data = nullptr) {
    if (!primitive) return from_data;
    if (to_data == nullptr) {
      buffer.resize(to.get_size());
      to_data = buffer.data();
    }
    dnnl::memory src(from, Engine(), from_data), dst(to, Engine(), to_data);
    primitive->execute(stream, {{DNNL_ARG_FROM, src}, {DNNL_ARG_TO, dst},
                                {DNNL_ARG_SCRATCHPAD, scratchpad->memory}});
    return to_data;
  }
};

dnnl::convolution_forward::primitive_desc ForwardDesc(const Problem& p) {
  return dnnl::convolution_forward::primitive_desc(
      Engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct,
      p.Src(p.Input()), p.AnyWeights(p.Input()), p.Bias(), p.Dst(p.Output()), p.Strides(),
      p.Dilates(), p.PadL(), p.PadR(), Attr());
}

// Each primitive type runs on the call's buffers in its custom call's order.
struct Forward {
  static constexpr Kind kKind = kForward;
  Variant variant;
  dnnl::convolution_forward::primitive_desc desc;
  dnnl::convolution_forward primitive;
  Scratchpad scratchpad;
  Reorder weights;
  Forward(const Problem& p, Variant v)
      : variant(v), desc(ForwardDesc(p)), primitive(desc), scratchpad(desc.scratchpad_desc()),
        weights(p.UserWeights(p.Input()), desc.weights_desc()) {}
  void Run(dnnl::stream& stream, void* const* b) {  // x, w, bias, y
    dnnl::memory src(desc.src_desc(), Engine(), b[0]);
    dnnl::memory wei(desc.weights_desc(), Engine(), weights.Run(stream, b[1]));
    dnnl::memory bias(desc.bias_desc(), Engine(), b[2]), dst(desc.dst_desc(), Engine(), b[3]);
    primitive.execute(stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wei},
                               {DNNL_ARG_BIAS, bias}, {DNNL_ARG_DST, dst},
                               {DNNL_ARG_SCRATCHPAD, scratchpad.memory}});
  }
};

struct BackwardData {
  static constexpr Kind kKind = kBackwardData;
  Variant variant;
  dnnl::convolution_backward_data::primitive_desc desc;
  dnnl::convolution_backward_data primitive;
  Scratchpad scratchpad;
  Reorder weights;
  BackwardData(const Problem& p, Variant v)
      : variant(v),
        desc(Engine(), dnnl::algorithm::convolution_direct, p.Src(p.Output()),
             p.AnyWeights(p.Input()), p.Dst(p.Input()), p.Strides(), p.Dilates(), p.PadL(),
             p.PadR(), ForwardDesc(p), Attr()),
        primitive(desc), scratchpad(desc.scratchpad_desc()),
        weights(p.UserWeights(p.Input()), desc.weights_desc()) {}
  void Run(dnnl::stream& stream, void* const* b) {  // dy, w, dx
    dnnl::memory diff_dst(desc.diff_dst_desc(), Engine(), b[0]);
    dnnl::memory wei(desc.weights_desc(), Engine(), weights.Run(stream, b[1]));
    dnnl::memory diff_src(desc.diff_src_desc(), Engine(), b[2]);
    primitive.execute(stream, {{DNNL_ARG_DIFF_DST, diff_dst}, {DNNL_ARG_WEIGHTS, wei},
                               {DNNL_ARG_DIFF_SRC, diff_src},
                               {DNNL_ARG_SCRATCHPAD, scratchpad.memory}});
  }
};

Problem Float32(Problem p) {
  p.bf16 = p.bf16_out = false;
  return p;
}

struct BackwardWeights {
  static constexpr Kind kKind = kBackwardWeights;
  Variant variant;
  dnnl::convolution_backward_weights::primitive_desc desc;
  dnnl::convolution_backward_weights primitive;
  Scratchpad scratchpad;
  Reorder weights;            // oneDNN's diff_weights layout -> HWIO
  std::vector<char> blocked;  // the gradient in oneDNN's layout, before that reorder
  Reorder src_up, dst_up;     // bf16 x and dy -> float32 copies, with variant.upconvert
  BackwardWeights(const Problem& user, Variant v)
      : variant(v),
        desc(Engine(), dnnl::algorithm::convolution_direct,
             Kernel(user, v).Src(Kernel(user, v).Input()), user.AnyWeights(dt::f32),
             user.Bias(), Kernel(user, v).Dst(Kernel(user, v).Input()), user.Strides(),
             user.Dilates(), user.PadL(), user.PadR(), ForwardDesc(Kernel(user, v)), Attr()),
        primitive(desc), scratchpad(desc.scratchpad_desc()),
        weights(desc.diff_weights_desc(), user.UserWeights(dt::f32)),
        blocked(weights.primitive ? desc.diff_weights_desc().get_size() : 0),
        src_up(user.Src(user.Input()), desc.src_desc()),
        dst_up(user.Dst(user.Input()), desc.diff_dst_desc()) {}
  static Problem Kernel(const Problem& user, Variant v) {
    return v.upconvert ? Float32(user) : user;
  }
  void Run(dnnl::stream& stream, void* const* b) {  // x, dy, dw, db
    dnnl::memory src(desc.src_desc(), Engine(), src_up.Run(stream, b[0]));
    dnnl::memory diff_dst(desc.diff_dst_desc(), Engine(), dst_up.Run(stream, b[1]));
    dnnl::memory diff_wei(desc.diff_weights_desc(), Engine(),
                          weights.primitive ? blocked.data() : b[2]);
    dnnl::memory diff_bias(desc.diff_bias_desc(), Engine(), b[3]);
    primitive.execute(stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, diff_dst},
                               {DNNL_ARG_DIFF_WEIGHTS, diff_wei}, {DNNL_ARG_DIFF_BIAS, diff_bias},
                               {DNNL_ARG_SCRATCHPAD, scratchpad.memory}});
    if (weights.primitive) weights.Run(stream, blocked.data(), b[2]);
  }
};

// The cached primitive of T for `p`, built on first use with its variant's thread count; call
// with Lock() held. The weight gradient is float32 whatever y's dtype.
template <typename T>
T& Cached(Problem p) {
  if (T::kKind == kBackwardWeights) p.bf16_out = false;
  static std::map<std::vector<int64_t>, std::unique_ptr<T>> cache;
  auto& entry = cache[p.Key(T::kKind)];
  if (!entry) {
    const Variant variant = Choose(p, T::kKind);
    ScopedThreads threads(variant.threads);
    entry = std::make_unique<T>(p, variant);
  }
  return *entry;
}

std::string Shape(ffi::Span<const int64_t> d) {
  std::string text = "(";
  for (size_t i = 0; i < d.size(); ++i) text += (i ? ", " : "") + std::to_string(d[i]);
  return text + ")";
}

std::string TypeName(ffi::DataType type) {
  switch (type) {
    case ffi::DataType::F32: return "f32";
    case ffi::DataType::BF16: return "bf16";
    case ffi::DataType::F16: return "f16";
    case ffi::DataType::F64: return "f64";
    default: return "dtype #" + std::to_string(static_cast<int>(type));
  }
}

// An operand's dtype checked against the allowed ones; "" when it is one of them.
std::string CheckType(const char* operand, ffi::DataType got,
                      const std::vector<ffi::DataType>& allowed) {
  for (ffi::DataType type : allowed) {
    if (got == type) return "";
  }
  std::string names;
  for (ffi::DataType type : allowed) names += (names.empty() ? "" : " or ") + TypeName(type);
  return std::string(operand) + " must be " + names + ", got " + TypeName(got);
}

// The problem of activations x (N, H, W, C), weights (KH, KW, C/G, O), output (N, OH, OW, O)
// and, where the call has one, bias (O); or the reason these shapes are not one convolution.
std::optional<Problem> MakeProblem(ffi::Span<const int64_t> x, ffi::Span<const int64_t> w,
                                   const ffi::Span<const int64_t>* b,
                                   ffi::Span<const int64_t> y, const Attributes& a, bool bf16,
                                   bool bf16_out, std::string& error) {
  const std::string shapes = "x " + Shape(x) + ", w " + Shape(w) +
                             (b ? ", bias " + Shape(*b) : "") + ", y " + Shape(y);
  if (x.size() != 4 || w.size() != 4 || y.size() != 4 || (b && b->size() != 1)) {
    error = "ranks must be x 4, w 4, bias 1, y 4, got " + shapes;
    return std::nullopt;
  }
  if (a.groups < 1 || a.stride_h < 1 || a.stride_w < 1 || a.dilation_h < 1 ||
      a.dilation_w < 1 || a.pad_top < 0 || a.pad_bottom < 0 || a.pad_left < 0 ||
      a.pad_right < 0 || a.threads < 1) {
    error = "strides, dilations, groups and threads must be >= 1 and paddings >= 0";
    return std::nullopt;
  }
  const Problem p{x[0], x[1], x[2], x[3], y[3], w[0], w[1], y[1], y[2], a.stride_h,
                  a.stride_w, a.pad_top, a.pad_bottom, a.pad_left, a.pad_right, a.dilation_h,
                  a.dilation_w, a.groups, bf16, bf16_out, a.threads};
  auto extent = [](int64_t in, int64_t pads, int64_t kernel, int64_t dilation,
                   int64_t stride) {
    const int64_t span = in + pads - dilation * (kernel - 1) - 1;
    return span < 0 ? 0 : span / stride + 1;
  };
  if (p.c % p.groups || p.o % p.groups || w[2] != p.c / p.groups || w[3] != p.o ||
      (b && (*b)[0] != p.o) || y[0] != p.n ||
      p.oh != extent(p.h, p.pad_top + p.pad_bottom, p.kh, p.dilation_h, p.stride_h) ||
      p.ow != extent(p.w, p.pad_left + p.pad_right, p.kw, p.dilation_w, p.stride_w) ||
      p.oh < 1 || p.ow < 1) {
    error = "shapes are not one convolution (groups " + std::to_string(a.groups) + "): " +
            shapes;
    return std::nullopt;
  }
  return p;
}

// One custom call: the dtype checks' first failure, else the problem's cached primitive of T
// run on `buffers` (in T's order) with its variant's threads.
template <typename T>
ffi::Error Execute(const char* what, std::initializer_list<std::string> type_errors,
                   ffi::Span<const int64_t> x, ffi::Span<const int64_t> w,
                   const ffi::Span<const int64_t>* b, ffi::Span<const int64_t> y,
                   const Attributes& attributes, bool bf16, bool bf16_out,
                   std::initializer_list<void*> buffers) {
  const std::string prefix = std::string("onednn_conv ") + what + ": ";
  for (const std::string& error : type_errors) {
    if (!error.empty()) return ffi::Error::InvalidArgument(prefix + error);
  }
  std::string error;
  const std::optional<Problem> p = MakeProblem(x, w, b, y, attributes, bf16, bf16_out, error);
  if (!p) return ffi::Error::InvalidArgument(prefix + error);
  try {
    std::lock_guard<std::mutex> hold(Lock());
    T& primitive = Cached<T>(*p);
    ScopedThreads threads(primitive.variant.threads);
    dnnl::stream stream(Engine());
    primitive.Run(stream, std::data(buffers));
    stream.wait();
  } catch (const std::exception& e) {
    return ffi::Error::Internal(prefix + e.what());
  }
  return ffi::Error::Success();
}

constexpr ffi::DataType kF32 = ffi::DataType::F32, kBF16 = ffi::DataType::BF16;

bool IsBf16(ffi::DataType type) { return type == kBF16; }

// A result's dtypes for inputs of `in`: float32, or bf16 too for bf16 inputs.
std::vector<ffi::DataType> OutputTypes(ffi::DataType in) {
  return IsBf16(in) ? std::vector<ffi::DataType>{kF32, kBF16} : std::vector<ffi::DataType>{kF32};
}

ffi::Error ConvForward(ffi::AnyBuffer x, ffi::AnyBuffer w, ffi::AnyBuffer b,
                       ffi::Result<ffi::AnyBuffer> y, Attributes attributes) {
  const ffi::DataType in = x.element_type(), out = y->element_type();
  const ffi::Span<const int64_t> bias = b.dimensions();
  const std::vector<ffi::DataType> outs = OutputTypes(in);
  return Execute<Forward>(
      "forward",
      {CheckType("x", in, {kF32, kBF16}), CheckType("w", w.element_type(), {in}),
       CheckType("bias", b.element_type(), {kF32}), CheckType("y", out, outs)},
      x.dimensions(), w.dimensions(), &bias, y->dimensions(), attributes,
      IsBf16(in), IsBf16(out), {x.untyped_data(), w.untyped_data(), b.untyped_data(),
                                y->untyped_data()});
}

ffi::Error ConvBackwardData(ffi::AnyBuffer dy, ffi::AnyBuffer w, ffi::Result<ffi::AnyBuffer> dx,
                            Attributes attributes) {
  const ffi::DataType in = dy.element_type(), out = dx->element_type();
  const std::vector<ffi::DataType> outs = OutputTypes(in);
  return Execute<BackwardData>(
      "backward data",
      {CheckType("dy", in, {kF32, kBF16}), CheckType("w", w.element_type(), {in}),
       CheckType("dx", out, outs)},
      dx->dimensions(), w.dimensions(), nullptr, dy.dimensions(),
      attributes, IsBf16(in), IsBf16(out),
      {dy.untyped_data(), w.untyped_data(), dx->untyped_data()});
}

ffi::Error ConvBackwardWeights(ffi::AnyBuffer x, ffi::AnyBuffer dy,
                               ffi::Result<ffi::AnyBuffer> dw, ffi::Result<ffi::AnyBuffer> db,
                               Attributes attributes) {
  const ffi::DataType in = x.element_type();
  const ffi::Span<const int64_t> bias = db->dimensions();
  return Execute<BackwardWeights>(
      "backward weights",
      {CheckType("x", in, {kF32, kBF16}), CheckType("dy", dy.element_type(), {in}),
       CheckType("dw", dw->element_type(), {kF32}), CheckType("db", db->element_type(), {kF32})},
      x.dimensions(), dw->dimensions(), &bias, dy.dimensions(), attributes,
      IsBf16(in), false,
      {x.untyped_data(), dy.untyped_data(), dw->untyped_data(), db->untyped_data()});
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoalnetOnednnConvForward, ConvForward,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attrs<Attributes>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoalnetOnednnConvBackwardData, ConvBackwardData,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attrs<Attributes>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoalnetOnednnConvBackwardWeights, ConvBackwardWeights,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Attrs<Attributes>());

// Called from Python (ctypes) while tracing, before a convolution is routed here: builds the
// three primitives of the problem (so that the first step does not pay for them) and writes
// the kernels oneDNN chose, "forward;backward data;backward weights", into `info`.
// `shape` is {n, h, w, c, o, kh, kw, oh, ow, stride_h, stride_w, pad_top, pad_bottom, pad_left,
// pad_right, dilation_h, dilation_w, groups, bf16, bf16_out, threads}. Returns 0, or 1 with the
// reason in `info` when oneDNN has no implementation.
extern "C" int goalnet_onednn_conv_prepare(const int64_t* shape, char* info, int64_t size) {
  auto write = [&](const std::string& text) {
    if (size > 0) {
      std::strncpy(info, text.c_str(), static_cast<size_t>(size - 1));
      info[size - 1] = '\0';
    }
  };
  try {
    const Problem p{shape[0],  shape[1],  shape[2],  shape[3],  shape[4],  shape[5],  shape[6],
                    shape[7],  shape[8],  shape[9],  shape[10], shape[11], shape[12], shape[13],
                    shape[14], shape[15], shape[16], shape[17], shape[18] != 0,
                    shape[19] != 0, shape[20]};
    if (p.threads < 1) {
      write("threads must be >= 1");
      return 1;
    }
    std::lock_guard<std::mutex> hold(Lock());
    const Forward& f = Cached<Forward>(p);
    const BackwardData& d = Cached<BackwardData>(p);
    const BackwardWeights& w = Cached<BackwardWeights>(p);
    auto name = [](const auto& primitive) {
      return std::string(primitive.desc.impl_info_str()) + "/" +
             std::to_string(primitive.variant.threads) + "t";
    };
    write(name(f) + ";" + name(d) + ";" + name(w) + (w.variant.upconvert ? " (float32)" : ""));
    return 0;
  } catch (const std::exception& e) {
    write(e.what());
    return 1;
  }
}

// "MAJOR.MINOR.PATCH" of the oneDNN library loaded.
extern "C" void goalnet_onednn_version(char* out, int64_t size) {
  const dnnl_version_t* v = dnnl_version();
  const std::string text = std::to_string(v->major) + "." + std::to_string(v->minor) + "." +
                           std::to_string(v->patch);
  if (size > 0) {
    std::strncpy(out, text.c_str(), static_cast<size_t>(size - 1));
    out[size - 1] = '\0';
  }
}
