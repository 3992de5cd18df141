// Gather-GEMM-scatter sparse convolution for XLA's CPU backend, called through the XLA FFI.
//
// Why native code: on CPU, XLA runs the blocked conv's (2048 x 64) @ (64 x 64) products at about
// two thirds of MKL's rate and its gathers and scatter-adds on one core; here the gather, the product
// and the scatter are one register-tiled loop (no gathered copy in memory) spread over XLA's
// intra-op thread pool. sparse/native.py compiles this file with the system C++ compiler at
// first use; without one the pure-XLA conv (sparse/ops.py) runs instead.
//
// Kernel maps are the blocked layout of kernel_map.blocks_from_pairs: (nb, B) source and
// destination rows and one kernel offset per block (-1 for padding blocks). Pairs whose rows are
// out of range (the padding pairs' zero / dump rows) are skipped.
//
// Determinism: every destination row is summed by one task, in pair order, and dW partials are
// per block and summed in block order, so results do not depend on the thread count.

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstring>
#include <memory>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// One hardware vector register of kW floats, and the tiles' register budget in those vectors:
// kAcc accumulators, panels of kPanel vectors (kW * kPanel output columns).
#if defined(__AVX512F__)
constexpr int kW = 16, kAcc = 24, kPanel = 4;  // 32 zmm registers
#elif defined(__AVX__)
constexpr int kW = 8, kAcc = 12, kPanel = 2;   // 16 ymm
#elif defined(__aarch64__)
constexpr int kW = 4, kAcc = 24, kPanel = 4;   // 32 NEON q registers
#else
constexpr int kW = 4, kAcc = 12, kPanel = 2;   // 16 xmm
#endif
typedef float vec __attribute__((vector_size(kW * sizeof(float))));

inline vec load(const float* p) { vec v; std::memcpy(&v, p, sizeof v); return v; }
inline void store(float* p, vec v) { std::memcpy(p, &v, sizeof v); }
template <class A, class B>
bool same_shape(const A& a, const B& b) {
  return a.size() == b.size() && std::equal(a.begin(), a.end(), b.begin());
}
inline int64_t round_up(int64_t a, int64_t m) { return (a + m - 1) / m * m; }

// Runs task(i) for i in [0, n) on the calling thread and up to pool.num_threads() - 1 helpers.
// The caller takes tasks too, so a busy pool delays the work but never deadlocks it; a helper
// that starts after the last task was taken returns without touching the caller's data.
template <class F>
void parallel_for(ffi::ThreadPool& pool, int64_t n, const F& task) {
  struct State { std::atomic<int64_t> next{0}, done{0}; };
  auto st = std::make_shared<State>();
  const F* fp = &task;
  auto worker = [st, fp, n]() {
    for (int64_t i; (i = st->next.fetch_add(1)) < n;) {
      (*fp)(i);
      st->done.fetch_add(1, std::memory_order_release);
    }
  };
  int64_t helpers = std::min<int64_t>(std::max<int64_t>(pool.num_threads(), 1), n) - 1;
  for (int64_t h = 0; h < helpers; ++h) pool.Schedule(decltype(worker)(worker));
  worker();
  while (st->done.load(std::memory_order_acquire) < n) std::this_thread::yield();
}

// out_r[0:ncols] += sum_c rows[r][c] * w[c, 0:kW*NV] for the n <= R rows of one tile.
template <int NV, int R>
void tile_product(const float* const* rows, int n, int64_t cin, const float* w, int64_t ldw,
                  float* const* outs, int64_t ncols) {
  vec acc[R][NV] = {};
  for (int64_t c = 0; c < cin; ++c) {
    vec wv[NV];
    for (int v = 0; v < NV; ++v) wv[v] = load(w + c * ldw + kW * v);
    for (int r = 0; r < R; ++r) {
      const float s = rows[r][c];
      for (int v = 0; v < NV; ++v) acc[r][v] += s * wv[v];
    }
  }
  for (int r = 0; r < n; ++r) {
    float* o = outs[r];
    for (int v = 0; v < NV; ++v) {
      if (kW * (v + 1) <= ncols) {
        store(o + kW * v, load(o + kW * v) + acc[r][v]);
      } else {
        for (int64_t j = kW * v; j < ncols; ++j) o[j] += acc[r][v][j - kW * v];
      }
    }
  }
}

struct Tile {
  const float* rows[kAcc];
  float* outs[kAcc];
  int n = 0;
  int cap = kAcc;  // rows per tile: kAcc / (the widest panel's vectors), fixed per conv
};

template <int R>
void panel_product(int nv, const Tile& t, int64_t cin, const float* w, int64_t ldw, float* const* outs,
                   int64_t ncols) {
  switch (nv) {  // only the tilings that fit the register budget are instantiated
    case 4: if constexpr (4 * R <= kAcc) tile_product<4, R>(t.rows, t.n, cin, w, ldw, outs, ncols); break;
    case 3: if constexpr (3 * R <= kAcc) tile_product<3, R>(t.rows, t.n, cin, w, ldw, outs, ncols); break;
    case 2: if constexpr (2 * R <= kAcc) tile_product<2, R>(t.rows, t.n, cin, w, ldw, outs, ncols); break;
    default: tile_product<1, R>(t.rows, t.n, cin, w, ldw, outs, ncols); break;
  }
}

// One tile through every panel of w (cin, ldw), ldw a multiple of kW >= cout.
void run_tile(Tile& t, int64_t cin, const float* w, int64_t ldw, int64_t cout) {
  if (t.n == 0) return;
  for (int r = t.n; r < t.cap; ++r) t.rows[r] = t.rows[0];  // unused rows: computed, not stored
  for (int64_t col = 0; col < ldw; col += kW * kPanel) {
    const int nv = static_cast<int>(std::min<int64_t>(kPanel, (ldw - col) / kW));
    float* outs[kAcc];
    for (int r = 0; r < t.n; ++r) outs[r] = t.outs[r] + col;
    const int64_t ncols = std::min<int64_t>(kW * kPanel, cout - col);
    switch (t.cap) {
      case kAcc: panel_product<kAcc>(nv, t, cin, w + col, ldw, outs, ncols); break;
      case kAcc / 2: panel_product<kAcc / 2>(nv, t, cin, w + col, ldw, outs, ncols); break;
      case kAcc / 3: panel_product<kAcc / 3>(nv, t, cin, w + col, ldw, outs, ncols); break;
      default: panel_product<kAcc / 4>(nv, t, cin, w + col, ldw, outs, ncols); break;
    }
  }
  t.n = 0;
}

// Weights (K, cin, cout) with rows padded to a multiple of kW columns (zeros), or the input
// itself when already aligned.
const float* padded_weights(const float* w, int64_t k, int64_t cin, int64_t cout, int64_t ldw,
                            std::vector<float>& buf) {
  if (ldw == cout) return w;
  buf.assign(k * cin * ldw, 0.f);
  for (int64_t i = 0; i < k * cin; ++i) std::memcpy(&buf[i * ldw], w + i * cout, cout * sizeof(float));
  return buf.data();
}

// out (n_dst, cout) = init + sum over pairs p: src[src_idx[p]] @ w[offset(p)].
ffi::Error GatherGemmScatterImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> init, ffi::Buffer<ffi::F32> src,
                                 ffi::Buffer<ffi::F32> weight, ffi::Buffer<ffi::S32> src_idx,
                                 ffi::Buffer<ffi::S32> dst_idx, ffi::Buffer<ffi::S32> offset,
                                 ffi::ResultBuffer<ffi::F32> out) {
  auto sd = src.dimensions(), wd = weight.dimensions(), od = init.dimensions();
  auto id = src_idx.dimensions();
  if (sd.size() != 2 || wd.size() != 3 || od.size() != 2 || id.size() != 2 || !same_shape(dst_idx.dimensions(), id) ||
      offset.dimensions().size() != 1 || offset.dimensions()[0] != id[0] || wd[1] != sd[1] || wd[2] != od[1]) {
    return ffi::Error::InvalidArgument("gather_gemm_scatter: expected init (n, cout), src (m, cin), "
                                       "weight (K, cin, cout), src_idx / dst_idx (nb, B), offset (nb,)");
  }
  const int64_t n_src = sd[0], cin = sd[1], n_dst = od[0], cout = od[1], K = wd[0];
  const int64_t nb = id[0], B = id[1];
  float* y = out->typed_data();
  if (y != init.typed_data()) std::memcpy(y, init.typed_data(), n_dst * cout * sizeof(float));
  const int64_t ldw = round_up(cout, kW);
  std::vector<float> wbuf;
  const float* w = padded_weights(weight.typed_data(), K, cin, cout, ldw, wbuf);
  const float* x = src.typed_data();
  const int32_t *si = src_idx.typed_data(), *di = dst_idx.typed_data(), *off = offset.typed_data();
  const int cap = kAcc / static_cast<int>(std::min<int64_t>(kPanel, ldw / kW));
  // tasks own disjoint destination row ranges: no two threads write one row
  const int64_t parts = std::max<int64_t>(1, std::min<int64_t>(pool.num_threads(), n_dst));
  parallel_for(pool, parts, [&](int64_t part) {
    const uint32_t lo = static_cast<uint32_t>(n_dst * part / parts);
    const uint32_t span = static_cast<uint32_t>(n_dst * (part + 1) / parts) - lo;
    Tile t;
    t.cap = cap;
    int32_t cur = -1;
    for (int64_t b = 0; b < nb; ++b) {
      const int32_t k = off[b];
      if (k < 0 || k >= K) continue;
      if (k != cur) { run_tile(t, cin, w + cur * cin * ldw, ldw, cout); cur = k; }
      for (int64_t j = b * B; j < (b + 1) * B; ++j) {
        const uint32_t d = static_cast<uint32_t>(di[j]), s = static_cast<uint32_t>(si[j]);
        if (d - lo >= span || s >= static_cast<uint32_t>(n_src)) continue;
        t.rows[t.n] = x + s * cin;
        t.outs[t.n] = y + static_cast<int64_t>(d) * cout;
        if (++t.n == t.cap) run_tile(t, cin, w + k * cin * ldw, ldw, cout);
      }
    }
    if (cur >= 0) run_tile(t, cin, w + cur * cin * ldw, ldw, cout);
  });
  return ffi::Error::Success();
}

constexpr int CT = kAcc / kPanel;  // cin rows per dW register tile (CT x NV accumulators)

// acc (CT rows of cin, kW*NV columns) += xs[p, c0:c0+CT]^T dys[p, col:col+16*NV] over n packed rows.
template <int NV>
void outer_panel(const float* xs, int64_t ldx, const float* dys, int64_t ldd, int64_t n, float* acc, int64_t lda) {
  vec a[CT][NV];
  for (int c = 0; c < CT; ++c)
    for (int v = 0; v < NV; ++v) a[c][v] = load(acc + c * lda + kW * v);
  for (int64_t p = 0; p < n; ++p) {
    vec d[NV];
    for (int v = 0; v < NV; ++v) d[v] = load(dys + p * ldd + kW * v);
    for (int c = 0; c < CT; ++c) {
      const float s = xs[p * ldx + c];
      for (int v = 0; v < NV; ++v) a[c][v] += s * d[v];
    }
  }
  for (int c = 0; c < CT; ++c)
    for (int v = 0; v < NV; ++v) store(acc + c * lda + kW * v, a[c][v]);
}

constexpr int64_t kChunk = 64;  // pairs packed at once: both packed panels stay in L1

// dw (K, cin, cout) = sum over pairs p: x[in_idx[p]]^T dy[out_idx[p]], grouped by the pair's offset.
ffi::Error GatherOuterImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> xbuf, ffi::Buffer<ffi::F32> dybuf,
                           ffi::Buffer<ffi::S32> in_idx, ffi::Buffer<ffi::S32> out_idx,
                           ffi::Buffer<ffi::S32> offset, ffi::ResultBuffer<ffi::F32> dwbuf) {
  auto xd = xbuf.dimensions(), dd = dybuf.dimensions(), wd = dwbuf->dimensions(), id = in_idx.dimensions();
  if (xd.size() != 2 || dd.size() != 2 || wd.size() != 3 || id.size() != 2 || !same_shape(out_idx.dimensions(), id) ||
      offset.dimensions().size() != 1 || offset.dimensions()[0] != id[0] || wd[1] != xd[1] || wd[2] != dd[1]) {
    return ffi::Error::InvalidArgument("gather_outer: expected x (n, cin), dy (m, cout), in_idx / out_idx "
                                       "(nb, B), offset (nb,), result (K, cin, cout)");
  }
  const int64_t n_x = xd[0], cin = xd[1], n_dy = dd[0], cout = dd[1], K = wd[0], nb = id[0], B = id[1];
  const int64_t ldo = round_up(cout, kW), ldc = round_up(cin, 6);  // padded panel widths
  const float *x = xbuf.typed_data(), *dy = dybuf.typed_data();
  const int32_t *ii = in_idx.typed_data(), *oi = out_idx.typed_data(), *off = offset.typed_data();
  std::vector<int64_t> blocks;  // real blocks, the tasks
  for (int64_t b = 0; b < nb; ++b)
    if (off[b] >= 0 && off[b] < K) blocks.push_back(b);
  const int64_t nt = static_cast<int64_t>(blocks.size());
  std::vector<float> partial(nt * ldc * ldo, 0.f);
  parallel_for(pool, nt, [&](int64_t t) {
    const int64_t b = blocks[t];
    float* acc = &partial[t * ldc * ldo];
    std::vector<float> xs(kChunk * ldc, 0.f), ds(kChunk * ldo, 0.f);
    for (int64_t j0 = b * B; j0 < (b + 1) * B;) {
      int64_t n = 0;
      for (; j0 < (b + 1) * B && n < kChunk; ++j0) {  // pack the next chunk of valid pairs
        const uint32_t i = static_cast<uint32_t>(ii[j0]), o = static_cast<uint32_t>(oi[j0]);
        if (i >= static_cast<uint32_t>(n_x) || o >= static_cast<uint32_t>(n_dy)) continue;
        std::memcpy(&xs[n * ldc], x + i * cin, cin * sizeof(float));
        std::memcpy(&ds[n * ldo], dy + static_cast<int64_t>(o) * cout, cout * sizeof(float));
        ++n;
      }
      for (int64_t col = 0; col < ldo; col += kW * kPanel) {
        const int nv = static_cast<int>(std::min<int64_t>(kPanel, (ldo - col) / kW));
        for (int64_t c = 0; c < ldc; c += CT) {
          float* a = acc + c * ldo + col;
          const float* xc = &xs[c];
          const float* dc = &ds[col];
          switch (nv) {
            case 4: if constexpr (kPanel >= 4) outer_panel<4>(xc, ldc, dc, ldo, n, a, ldo); break;
            case 3: if constexpr (kPanel >= 3) outer_panel<3>(xc, ldc, dc, ldo, n, a, ldo); break;
            case 2: outer_panel<2>(xc, ldc, dc, ldo, n, a, ldo); break;
            default: outer_panel<1>(xc, ldc, dc, ldo, n, a, ldo); break;
          }
        }
      }
    }
  });
  float* dw = dwbuf->typed_data();
  std::memset(dw, 0, K * cin * cout * sizeof(float));
  for (int64_t t = 0; t < nt; ++t) {  // block order: a fixed summation order
    float* dk = dw + off[blocks[t]] * cin * cout;
    const float* pt = &partial[t * ldc * ldo];
    for (int64_t c = 0; c < cin; ++c)
      for (int64_t o = 0; o < cout; ++o) dk[c * cout + o] += pt[c * ldo + o];
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(LargeadGatherGemmScatter, GatherGemmScatterImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(LargeadGatherOuter, GatherOuterImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
