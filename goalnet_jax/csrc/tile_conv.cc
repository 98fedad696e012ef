// Stride-1 'SAME' 3x3 / 1x1 convolutions (NHWC, bf16 inputs, float32 accumulation and output)
// as implicit GEMMs on Intel AMX tiles, exposed to XLA:CPU as FFI custom calls.
//
// Built twice from this one file (goalnet_jax/native_conv.py compiles it on first use):
//   GOALNET_TILE_AMX=1  the AMX instructions (tileloadd, tdpbf16ps, tilestored);
//   GOALNET_TILE_AMX=0  the same eight tile registers emulated in C++, instruction for
//                       instruction, so the address arithmetic and packing below are tested on
//                       machines without AMX.
//
// Layouts (prepared by the JAX wrapper, see native_conv.py):
//   x     bf16 (..., N, R, Cp)            the zero-padded input, rows of the padded width Wp
//                                         flattened into R pixels; Cp a multiple of 32.
//   w     bf16 (..., T, Cp/32, Op/16, 16, 32)  weights per tap in bf16 pairs (VNNI): element
//                                         [t][kb][ob][r][2n+j] = W[t][32kb+2r+j][16ob+n].
//   out   f32  (..., N, H, W, O)
// Output pixel q = h*Wp + w of the padded-width grid reads input pixel q + (ty*Wp + tx) for
// tap (ty, tx), so a 16-pixel A tile is 16 consecutive flattened pixels (rows of 32 channels,
// the channel stride apart) whatever the image width; the pixels with w >= W are computed and
// dropped.
//
// Weight gradient: dW[t][c][o] = sum_q x[q + off_t][c] * dy[q][o], a GEMM over pixels:
//   xt    bf16 (..., N, Cp, R)            the padded input transposed: A tiles are 16 channels
//                                         x 32 consecutive pixels, at any tap offset;
//   dyp   bf16 (..., N, M/2, Op, 2)       the output gradient on the padded-width grid (zero
//                                         where w >= W) in pixel pairs: B tiles;
//   dw    f32  (..., T, Cp, Op).
//
// Leading dimensions ("...") come from jax.vmap (vmap_method="expand_dims"): each operand's
// leading extent is 1 or the output's.

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include <sys/syscall.h>
#include <unistd.h>

#include "xla/ffi/api/ffi.h"

#if GOALNET_TILE_AMX
#include <immintrin.h>
#endif

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kTileRows = 16;          // pixels (A), pixel pairs (B), rows of C
constexpr int64_t kTileK = 32;             // bf16 elements along K in one A-tile row
constexpr int64_t kTileN = 16;             // float32 columns of C
constexpr int64_t kBlockPixels = 2 * kTileRows;  // two A tiles per step: 32 output pixels
constexpr int64_t kForwardChunk = 8 * kBlockPixels;  // pixels per forward work item
constexpr int64_t kGradChunk = 16 * kBlockPixels;    // pixels per weight-gradient work item
constexpr int64_t kPackedTile = kTileRows * kTileK;  // bf16 elements in one B tile

// Tile registers: C[i][j] accumulators are 0..3 (tile i + 2j), A tiles 4, 5, B tiles 6, 7.
#if GOALNET_TILE_AMX

struct alignas(64) TileConfig {
  uint8_t palette_id;
  uint8_t start_row;
  uint8_t reserved[14];
  uint16_t bytes_per_row[16];
  uint8_t rows[16];
};

void ConfigureTiles() {
  TileConfig config{};
  config.palette_id = 1;
  for (int t = 0; t < 8; ++t) {
    config.bytes_per_row[t] = 64;
    config.rows[t] = kTileRows;
  }
  _tile_loadconfig(&config);
}
void ReleaseTiles() { _tile_release(); }

#define TILE_ZERO(t) _tile_zero(t)
#define TILE_LOAD(t, ptr, stride) _tile_loadd(t, ptr, stride)
#define TILE_STORE(t, ptr, stride) _tile_stored(t, ptr, stride)
#define TILE_DPBF16(c, a, b) _tile_dpbf16ps(c, a, b)

#else  // Emulated tiles: eight 16-row x 64-byte registers per thread.

struct alignas(64) TileFile {
  uint8_t bytes[8][kTileRows][64];
};
thread_local TileFile tiles;

inline float Bf16ToFloat(uint16_t value) {
  uint32_t bits = static_cast<uint32_t>(value) << 16;
  float result;
  std::memcpy(&result, &bits, sizeof(result));
  return result;
}

void ConfigureTiles() {}
void ReleaseTiles() {}
void TileZero(int t) { std::memset(tiles.bytes[t], 0, sizeof(tiles.bytes[t])); }
void TileLoad(int t, const void* ptr, int64_t stride) {
  for (int64_t r = 0; r < kTileRows; ++r)
    std::memcpy(tiles.bytes[t][r], static_cast<const uint8_t*>(ptr) + r * stride, 64);
}
void TileStore(int t, void* ptr, int64_t stride) {
  for (int64_t r = 0; r < kTileRows; ++r)
    std::memcpy(static_cast<uint8_t*>(ptr) + r * stride, tiles.bytes[t][r], 64);
}
// TDPBF16PS: C[m][n] += A[m][2k] * B[k][2n] + A[m][2k+1] * B[k][2n+1], as two float32 FMAs in
// that order (the instruction's pseudo-code).
void TileDpbf16(int c, int a, int b) {
  float b_pairs[kTileRows][2][kTileN];
  for (int64_t k = 0; k < kTileRows; ++k) {
    const auto* row = reinterpret_cast<const uint16_t*>(tiles.bytes[b][k]);
    for (int64_t n = 0; n < kTileN; ++n) {
      b_pairs[k][0][n] = Bf16ToFloat(row[2 * n]);
      b_pairs[k][1][n] = Bf16ToFloat(row[2 * n + 1]);
    }
  }
  for (int64_t m = 0; m < kTileRows; ++m) {
    auto* acc = reinterpret_cast<float*>(tiles.bytes[c][m]);
    const auto* a_row = reinterpret_cast<const uint16_t*>(tiles.bytes[a][m]);
    for (int64_t k = 0; k < kTileRows; ++k) {
      const float a0 = Bf16ToFloat(a_row[2 * k]), a1 = Bf16ToFloat(a_row[2 * k + 1]);
      for (int64_t n = 0; n < kTileN; ++n) {
        acc[n] = __builtin_fmaf(a0, b_pairs[k][0][n], acc[n]);
        acc[n] = __builtin_fmaf(a1, b_pairs[k][1][n], acc[n]);
      }
    }
  }
}

#define TILE_ZERO(t) TileZero(t)
#define TILE_LOAD(t, ptr, stride) TileLoad(t, ptr, stride)
#define TILE_STORE(t, ptr, stride) TileStore(t, ptr, stride)
#define TILE_DPBF16(c, a, b) TileDpbf16(c, a, b)

#endif

int64_t Product(ffi::Span<const int64_t> dims, size_t begin, size_t end) {
  int64_t result = 1;
  for (size_t i = begin; i < end; ++i) result *= dims[i];
  return result;
}

// Runs body(item, worker) for item in [0, items) on `threads` workers: the calling thread and
// threads - 1 tasks on XLA's intra-op pool. The caller waits only for claimed items, never for
// a task to start, so a busy pool cannot deadlock the call; the state is shared so tasks that
// start after the work is done find nothing to claim.
struct ParallelJob {
  std::atomic<int64_t> next_item{0};
  std::atomic<int64_t> finished_items{0};
  std::atomic<int> next_worker{0};
  int64_t items = 0;
  std::function<void(int64_t, int)> body;
  std::mutex mutex;
  std::condition_variable all_finished;
};

void RunWorker(ParallelJob& job) {
  const int worker = job.next_worker.fetch_add(1);
  bool configured = false;
  for (int64_t item; (item = job.next_item.fetch_add(1)) < job.items;) {
    if (!configured) {
      ConfigureTiles();
      configured = true;
    }
    job.body(item, worker);
    if (job.finished_items.fetch_add(1) + 1 == job.items) {
      std::lock_guard<std::mutex> lock(job.mutex);
      job.all_finished.notify_all();
    }
  }
  if (configured) ReleaseTiles();
}

int WorkerCount(ffi::ThreadPool& pool, int64_t requested, int64_t items) {
  int64_t available = pool.num_threads();
  if (available < 1) available = 1;
  int64_t workers = requested > 0 ? requested : available;
  if (workers > items) workers = items;
  return static_cast<int>(workers < 1 ? 1 : workers);
}

void ParallelFor(ffi::ThreadPool& pool, int workers, int64_t items,
                 std::function<void(int64_t, int)> body) {
  auto job = std::make_shared<ParallelJob>();
  job->items = items;
  job->body = std::move(body);
  for (int i = 1; i < workers; ++i) pool.Schedule([job] { RunWorker(*job); });
  RunWorker(*job);
  std::unique_lock<std::mutex> lock(job->mutex);
  job->all_finished.wait(lock, [&] { return job->finished_items.load() == job->items; });
}

// ----------------------------------------------------------------------------------- forward

struct ForwardShape {
  int64_t batch, images, x_batch, w_batch;  // vmap batch, images per batch, operand extents
  int64_t height, width, padded_width, kernel, rows, channels, out_channels, out_blocks;
  int64_t flat_pixels;  // padded-width output pixels computed, a multiple of kBlockPixels
};

// 32 output pixels from q0 x 16*NB output channels from block ob0 into acc[32][32].
template <int NB>
void ForwardBlock(const uint16_t* x, const uint16_t* w, const ForwardShape& s, int64_t q0,
                  int64_t ob0, float* acc) {
  TILE_ZERO(0);
  TILE_ZERO(1);
  if constexpr (NB == 2) {
    TILE_ZERO(2);
    TILE_ZERO(3);
  }
  const int64_t k_blocks = s.channels / kTileK;
  const int64_t x_stride = s.channels * 2;
  for (int64_t t = 0; t < s.kernel * s.kernel; ++t) {
    const int64_t offset = (t / s.kernel) * s.padded_width + t % s.kernel;
    const uint16_t* a = x + (q0 + offset) * s.channels;
    const uint16_t* b = w + (t * k_blocks * s.out_blocks + ob0) * kPackedTile;
    for (int64_t kb = 0; kb < k_blocks; ++kb) {
      TILE_LOAD(4, a + kb * kTileK, x_stride);
      TILE_LOAD(5, a + kTileRows * s.channels + kb * kTileK, x_stride);
      const uint16_t* b_tile = b + kb * s.out_blocks * kPackedTile;
      TILE_LOAD(6, b_tile, 64);
      TILE_DPBF16(0, 4, 6);
      TILE_DPBF16(1, 5, 6);
      if constexpr (NB == 2) {
        TILE_LOAD(7, b_tile + kPackedTile, 64);
        TILE_DPBF16(2, 4, 7);
        TILE_DPBF16(3, 5, 7);
      }
    }
  }
  constexpr int64_t kAccStride = 2 * kTileN * sizeof(float);
  TILE_STORE(0, acc, kAccStride);
  TILE_STORE(1, acc + kTileRows * 2 * kTileN, kAccStride);
  if constexpr (NB == 2) {
    TILE_STORE(2, acc + kTileN, kAccStride);
    TILE_STORE(3, acc + kTileRows * 2 * kTileN + kTileN, kAccStride);
  }
}

void ForwardItem(const uint16_t* x_all, const uint16_t* w_all, float* out_all,
                 const ForwardShape& s, int64_t item) {
  const int64_t chunks = s.flat_pixels / kForwardChunk + (s.flat_pixels % kForwardChunk != 0);
  const int64_t image = item / chunks, chunk = item % chunks;
  const int64_t b = image / s.images, n = image % s.images;
  const uint16_t* x = x_all + ((s.x_batch == 1 ? 0 : b) * s.images + n) * s.rows * s.channels;
  const uint16_t* w = w_all + (s.w_batch == 1 ? 0 : b) * (s.kernel * s.kernel) *
                                  (s.channels / kTileK) * s.out_blocks * kPackedTile;
  float* out = out_all + image * s.height * s.width * s.out_channels;
  alignas(64) float acc[kBlockPixels * 2 * kTileN];
  const int64_t q_end = std::min(s.flat_pixels, (chunk + 1) * kForwardChunk);
  for (int64_t q0 = chunk * kForwardChunk; q0 < q_end; q0 += kBlockPixels) {
    for (int64_t ob0 = 0; ob0 < s.out_blocks; ob0 += 2) {
      const int nb = s.out_blocks - ob0 >= 2 ? 2 : 1;
      if (nb == 2) ForwardBlock<2>(x, w, s, q0, ob0, acc);
      else ForwardBlock<1>(x, w, s, q0, ob0, acc);
      const int64_t o_begin = ob0 * kTileN;
      const int64_t o_count = std::min(s.out_channels - o_begin, nb * kTileN);
      for (int64_t i = 0; i < kBlockPixels; ++i) {
        const int64_t q = q0 + i, h = q / s.padded_width, col = q % s.padded_width;
        if (h >= s.height || col >= s.width) continue;
        std::memcpy(out + (h * s.width + col) * s.out_channels + o_begin,
                    acc + i * 2 * kTileN, o_count * sizeof(float));
      }
    }
  }
}

ffi::Error ConvForward(ffi::ThreadPool pool, ffi::Buffer<ffi::BF16> x,
                       ffi::Buffer<ffi::BF16> w, ffi::ResultBuffer<ffi::F32> out,
                       int64_t kernel, int64_t threads) {
  const auto xd = x.dimensions(), wd = w.dimensions(), od = out->dimensions();
  if (xd.size() < 3 || wd.size() < 5 || od.size() < 4 || xd.size() - 3 != od.size() - 4 ||
      wd.size() - 5 != od.size() - 4)
    return ffi::Error::InvalidArgument("tile_conv forward: unexpected operand ranks");
  ForwardShape s;
  const size_t lead = od.size() - 4;
  s.batch = Product(od, 0, lead);
  s.x_batch = Product(xd, 0, lead);
  s.w_batch = Product(wd, 0, lead);
  s.images = od[lead];
  s.height = od[lead + 1];
  s.width = od[lead + 2];
  s.out_channels = od[lead + 3];
  s.kernel = kernel;
  s.padded_width = s.width + kernel - 1;
  s.rows = xd[lead + 1];
  s.channels = xd[lead + 2];
  s.out_blocks = wd[lead + 2];
  const int64_t pixels = s.height * s.padded_width;
  s.flat_pixels = (pixels + kBlockPixels - 1) / kBlockPixels * kBlockPixels;
  if ((kernel != 1 && kernel != 3) || wd[lead] != kernel * kernel ||
      xd[lead] != s.images || s.channels % kTileK != 0 || wd[lead + 1] * kTileK != s.channels ||
      wd[lead + 3] != kTileRows || wd[lead + 4] != kTileK ||
      s.out_blocks * kTileN < s.out_channels ||
      s.rows < s.flat_pixels + (kernel - 1) * (s.padded_width + 1) ||
      (s.x_batch != 1 && s.x_batch != s.batch) || (s.w_batch != 1 && s.w_batch != s.batch))
    return ffi::Error::InvalidArgument("tile_conv forward: operand shapes do not match");
  const uint16_t* x_data = reinterpret_cast<const uint16_t*>(x.typed_data());
  const uint16_t* w_data = reinterpret_cast<const uint16_t*>(w.typed_data());
  float* out_data = out->typed_data();
  const int64_t chunks = (s.flat_pixels + kForwardChunk - 1) / kForwardChunk;
  const int64_t items = s.batch * s.images * chunks;
  ParallelFor(pool, WorkerCount(pool, threads, items), items, [&](int64_t item, int) {
    ForwardItem(x_data, w_data, out_data, s, item);
  });
  return ffi::Error::Success();
}

// ----------------------------------------------------------------------------- weight gradient

struct GradShape {
  int64_t batch, images, x_batch, dy_batch;
  int64_t padded_width, kernel, rows, channels, out_channels, flat_pixels;
};

// Adds the gradient of channels c0..c0+31 x outputs o0..o0+16*NB-1 at tap offset `offset`
// over pixels [q_begin, q_end) to dw (rows of Op floats).
template <int NB>
void GradBlock(const uint16_t* xt, const uint16_t* dyp, const GradShape& s, int64_t offset,
               int64_t q_begin, int64_t q_end, int64_t c0, int64_t o0, float* dw) {
  const int64_t dw_stride = s.out_channels * sizeof(float);
  float* c_top = dw + c0 * s.out_channels + o0;
  float* c_bottom = c_top + kTileRows * s.out_channels;
  TILE_LOAD(0, c_top, dw_stride);
  TILE_LOAD(1, c_bottom, dw_stride);
  if constexpr (NB == 2) {
    TILE_LOAD(2, c_top + kTileN, dw_stride);
    TILE_LOAD(3, c_bottom + kTileN, dw_stride);
  }
  const int64_t xt_stride = s.rows * 2, dy_stride = s.out_channels * 2 * 2;
  const uint16_t* a = xt + c0 * s.rows + offset;
  for (int64_t q = q_begin; q < q_end; q += kTileK) {
    TILE_LOAD(4, a + q, xt_stride);
    TILE_LOAD(5, a + kTileRows * s.rows + q, xt_stride);
    const uint16_t* b = dyp + (q / 2 * s.out_channels + o0) * 2;
    TILE_LOAD(6, b, dy_stride);
    TILE_DPBF16(0, 4, 6);
    TILE_DPBF16(1, 5, 6);
    if constexpr (NB == 2) {
      TILE_LOAD(7, b + kTileN * 2, dy_stride);
      TILE_DPBF16(2, 4, 7);
      TILE_DPBF16(3, 5, 7);
    }
  }
  TILE_STORE(0, c_top, dw_stride);
  TILE_STORE(1, c_bottom, dw_stride);
  if constexpr (NB == 2) {
    TILE_STORE(2, c_top + kTileN, dw_stride);
    TILE_STORE(3, c_bottom + kTileN, dw_stride);
  }
}

ffi::Error ConvWeightGrad(ffi::ThreadPool pool, ffi::Buffer<ffi::BF16> xt,
                          ffi::Buffer<ffi::BF16> dyp, ffi::ResultBuffer<ffi::F32> dw,
                          int64_t kernel, int64_t width, int64_t threads) {
  const auto xd = xt.dimensions(), dd = dyp.dimensions(), wd = dw->dimensions();
  if (xd.size() < 3 || dd.size() < 4 || wd.size() < 3 || xd.size() - 3 != wd.size() - 3 ||
      dd.size() - 4 != wd.size() - 3)
    return ffi::Error::InvalidArgument("tile_conv weight gradient: unexpected operand ranks");
  GradShape s;
  const size_t lead = wd.size() - 3;
  s.batch = Product(wd, 0, lead);
  s.x_batch = Product(xd, 0, lead);
  s.dy_batch = Product(dd, 0, lead);
  s.images = xd[lead];
  s.channels = xd[lead + 1];
  s.rows = xd[lead + 2];
  s.flat_pixels = dd[lead + 1] * 2;
  s.out_channels = dd[lead + 2];
  s.kernel = kernel;
  s.padded_width = width + kernel - 1;
  const int64_t taps = kernel * kernel;
  if ((kernel != 1 && kernel != 3) || dd[lead] != s.images || dd[lead + 3] != 2 ||
      wd[lead] != taps || wd[lead + 1] != s.channels || wd[lead + 2] != s.out_channels ||
      s.channels % kTileK != 0 || s.out_channels % kTileN != 0 ||
      s.flat_pixels % kBlockPixels != 0 ||
      s.rows < s.flat_pixels + (kernel - 1) * (s.padded_width + 1) ||
      (s.x_batch != 1 && s.x_batch != s.batch) || (s.dy_batch != 1 && s.dy_batch != s.batch))
    return ffi::Error::InvalidArgument("tile_conv weight gradient: operand shapes do not match");
  const auto* xt_data = reinterpret_cast<const uint16_t*>(xt.typed_data());
  const auto* dy_data = reinterpret_cast<const uint16_t*>(dyp.typed_data());
  const int64_t grad_size = taps * s.channels * s.out_channels;  // per vmap batch entry
  const int64_t chunks = (s.flat_pixels + kGradChunk - 1) / kGradChunk;
  const int64_t items = s.batch * s.images * chunks;
  const int workers = WorkerCount(pool, threads, items);
  // One float32 partial sum per worker (summed below): work items split the pixels.
  std::vector<float> partials(static_cast<size_t>(workers) * s.batch * grad_size, 0.0f);
  ParallelFor(pool, workers, items, [&](int64_t item, int worker) {
    const int64_t image = item / chunks, chunk = item % chunks;
    const int64_t b = image / s.images, n = image % s.images;
    const uint16_t* x = xt_data + ((s.x_batch == 1 ? 0 : b) * s.images + n) * s.channels * s.rows;
    const uint16_t* dy =
        dy_data + ((s.dy_batch == 1 ? 0 : b) * s.images + n) * s.flat_pixels * s.out_channels;
    float* grad = partials.data() + (static_cast<int64_t>(worker) * s.batch + b) * grad_size;
    const int64_t q_begin = chunk * kGradChunk;
    const int64_t q_end = std::min(s.flat_pixels, q_begin + kGradChunk);
    for (int64_t t = 0; t < taps; ++t) {
      const int64_t offset = (t / kernel) * s.padded_width + t % kernel;
      float* grad_t = grad + t * s.channels * s.out_channels;
      for (int64_t c0 = 0; c0 < s.channels; c0 += kTileK) {
        for (int64_t o0 = 0; o0 < s.out_channels; o0 += 2 * kTileN) {
          if (s.out_channels - o0 >= 2 * kTileN)
            GradBlock<2>(x, dy, s, offset, q_begin, q_end, c0, o0, grad_t);
          else
            GradBlock<1>(x, dy, s, offset, q_begin, q_end, c0, o0, grad_t);
        }
      }
    }
  });
  float* out = dw->typed_data();
  const int64_t total = s.batch * grad_size;
  std::memcpy(out, partials.data(), total * sizeof(float));
  for (int worker = 1; worker < workers; ++worker) {
    const float* partial = partials.data() + static_cast<int64_t>(worker) * total;
    for (int64_t i = 0; i < total; ++i) out[i] += partial[i];
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoalnetTileConvForward, ConvForward,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("kernel")
                                  .Attr<int64_t>("threads"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(GoalnetTileConvWeightGrad, ConvWeightGrad,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Arg<ffi::Buffer<ffi::BF16>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("kernel")
                                  .Attr<int64_t>("width")
                                  .Attr<int64_t>("threads"));

// 0 when this process may use AMX tile data (asks Linux once, ARCH_REQ_XCOMP_PERM for
// XFEATURE_XTILEDATA), else the errno of the refusal. The emulated build needs no permission.
extern "C" int goalnet_tile_conv_prepare() {
#if GOALNET_TILE_AMX
  constexpr int kArchReqXcompPerm = 0x1023;
  constexpr int kXfeatureXtiledata = 18;
  if (syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) != 0) return errno;
#endif
  return 0;
}

// 1 for the AMX build, 0 for the emulated one.
extern "C" int goalnet_tile_conv_uses_amx() { return GOALNET_TILE_AMX; }
