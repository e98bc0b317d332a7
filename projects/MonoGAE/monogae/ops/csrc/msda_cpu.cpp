// Multi-scale deformable attention, CPU kernels (forward and backward).
//
// Plain C ABI, no torch headers: the library is built with the system C++
// compiler in about a second by monogae/ops/_ext_loader.py and called through
// ctypes (which releases the GIL, so Python threads run disjoint ranges in
// parallel).  The arithmetic mirrors mmcv's PyTorch fallback
// (multi_scale_deformable_attn_pytorch = F.grid_sample(bilinear, zeros,
// align_corners=False) per level + attention-weighted sum):
//
//   grid = 2 * loc - 1;  x = (grid_x + 1) * (W / 2) - 0.5   (same for y with H;
//   the multiply-subtract optionally fused, see unnormalize())
//   x0 = floor(x), wx = x - x0, ex = 1 - wx  (n / s likewise for y)
//   nw = s*ex, ne = s*wx, sw = n*ex, se = n*wx; corners outside the map read 0.
//
// Layouts (all C-contiguous):
//   value              (B, K, Hh, D)        K = sum_l H_l * W_l
//   spatial_shapes     (L, 2) int64         (H_l, W_l)
//   level_start_index  (L,)   int64
//   sampling_locations (B, Q, Hh, L, P, 2)  normalised (x, y), 0..1 covers the map
//   attention_weights  (B, Q, Hh, L, P)
//   output             (B, Q, Hh, D)
//
// Non-finite sampling locations contribute nothing (and get zero gradient).
//
// Threads: built with -fopenmp, the *_omp entry points split [0, total) over one
// OpenMP parallel region.  The library then links libgomp.so.1, which resolves to
// the copy torch has already loaded, so the kernel runs on torch's own OpenMP team:
// no second pool competing with torch's (spin-waiting) workers for the cores.
// Python uses them only when asked (MONOGAE_MSDA_OPENMP=1); by default, and without
// OpenMP, it calls the range entry points from a small thread pool, which measured
// faster with the passive OpenMP waiting the tools set (see _ext_loader.run_kernel).
#include <cmath>
#include <cstdint>
#include <cstring>
#ifdef _OPENMP
#include <omp.h>
#endif

namespace {

struct Dims {
  int64_t B, K, Hh, D, Q, L, P;
  bool fused;  // fused multiply-add in the coordinate unnormalisation
};

template <typename T>
struct Bilinear {
  // Valid flags per corner (nw, ne, sw, se), their value offsets (in rows of D
  // elements relative to the level start) and the interpolation quantities.
  bool ok[4];
  int64_t row[4];
  T wgt[4];
  T n, s, w, e;
};

// Pixel coordinate from a normalised one: grid = 2 loc - 1, then
// (grid + 1) * (size / 2) - 0.5, the last multiply-subtract fused (one rounding)
// when `fused` is set, as ATen's vectorised grid_sample kernels compiled with FMA
// do (monogae/ops/msda.py probes the installed torch and sets the flag).
template <typename T>
inline T unnormalize(T loc, int64_t size, bool fused) {
  const T g1 = (loc * T(2) - T(1)) + T(1);
  const T half = static_cast<T>(size) / T(2);
  return fused ? std::fma(g1, half, T(-0.5)) : g1 * half - T(0.5);
}

// Returns false when the sample cannot touch the map (also for NaN/inf).
template <typename T>
inline bool bilinear_setup(T loc_x, T loc_y, int64_t Hl, int64_t Wl, bool fused,
                           Bilinear<T>& b) {
  const T x = unnormalize(loc_x, Wl, fused);
  const T y = unnormalize(loc_y, Hl, fused);
  // x in [-1, W] keeps every case where a corner is inside (a corner with zero
  // weight still carries a location gradient at x == -1); NaN fails here.
  if (!(x >= T(-1) && x <= static_cast<T>(Wl) && y >= T(-1) && y <= static_cast<T>(Hl))) {
    return false;
  }
  const T xf = std::floor(x);
  const T yf = std::floor(y);
  const int64_t x0 = static_cast<int64_t>(xf);
  const int64_t y0 = static_cast<int64_t>(yf);
  b.w = x - xf;
  b.e = T(1) - b.w;
  b.n = y - yf;
  b.s = T(1) - b.n;
  b.wgt[0] = b.s * b.e;
  b.wgt[1] = b.s * b.w;
  b.wgt[2] = b.n * b.e;
  b.wgt[3] = b.n * b.w;
  const bool xw = x0 >= 0 && x0 < Wl, xe = x0 + 1 >= 0 && x0 + 1 < Wl;
  const bool yn = y0 >= 0 && y0 < Hl, ys = y0 + 1 >= 0 && y0 + 1 < Hl;
  b.ok[0] = xw && yn;
  b.ok[1] = xe && yn;
  b.ok[2] = xw && ys;
  b.ok[3] = xe && ys;
  b.row[0] = y0 * Wl + x0;
  b.row[1] = b.row[0] + 1;
  b.row[2] = b.row[0] + Wl;
  b.row[3] = b.row[2] + 1;
  return b.ok[0] || b.ok[1] || b.ok[2] || b.ok[3];
}

// a * b + c with one rounding (FUSED) or two, as ATen's grid_sample does.
template <bool FUSED, typename T>
inline T madd(T a, T b, T c) {
  if constexpr (FUSED) {
    return std::fma(a, b, c);
  } else {
    return a * b + c;
  }
}

// Forward over flattened (b, q) indices [begin, end).
template <typename T, bool FUSED>
void forward_range(const T* __restrict value, const int64_t* shapes, const int64_t* starts,
                   const T* __restrict loc, const T* __restrict attn, T* __restrict out,
                   Dims d, int64_t begin, int64_t end) {
  const int64_t D = d.D, Hh = d.Hh, LP = d.L * d.P;
  T* acc = new T[D];
  T* tmp = new T[D];
  for (int64_t bq = begin; bq < end; ++bq) {
    const int64_t b = bq / d.Q;
    for (int64_t h = 0; h < Hh; ++h) {
      const int64_t sq = bq * Hh + h;  // (b, q, h)
      const T* lp = loc + sq * LP * 2;
      const T* ap = attn + sq * LP;
      std::memset(acc, 0, sizeof(T) * D);
      for (int64_t l = 0; l < d.L; ++l) {
        const int64_t Hl = shapes[2 * l], Wl = shapes[2 * l + 1];
        const T* vbase = value + ((b * d.K + starts[l]) * Hh + h) * D;
        for (int64_t p = 0; p < d.P; ++p) {
          const int64_t i = l * d.P + p;
          Bilinear<T> bl;
          if (!bilinear_setup(lp[2 * i], lp[2 * i + 1], Hl, Wl, d.fused, bl)) continue;
          const T a = ap[i];
          const T zero = T(0);
          const T* v0 = bl.ok[0] ? vbase + bl.row[0] * Hh * D : nullptr;
          const T* v1 = bl.ok[1] ? vbase + bl.row[1] * Hh * D : nullptr;
          const T* v2 = bl.ok[2] ? vbase + bl.row[2] * Hh * D : nullptr;
          const T* v3 = bl.ok[3] ? vbase + bl.row[3] * Hh * D : nullptr;
          // interpolated = ((nw*v_nw + ne*v_ne) + sw*v_sw) + se*v_se, in grid_sample's
          // order and (FUSED) with its contractions; missing corners add exact zeros.
          const T w0 = bl.wgt[0], w1 = bl.wgt[1], w2 = bl.wgt[2], w3 = bl.wgt[3];
          if (v1) { for (int64_t c = 0; c < D; ++c) tmp[c] = v1[c] * w1; }
          else { for (int64_t c = 0; c < D; ++c) tmp[c] = zero; }
          if (v0) { for (int64_t c = 0; c < D; ++c) tmp[c] = madd<FUSED>(v0[c], w0, tmp[c]); }
          if (v2) { for (int64_t c = 0; c < D; ++c) tmp[c] = madd<FUSED>(v2[c], w2, tmp[c]); }
          if (v3) { for (int64_t c = 0; c < D; ++c) tmp[c] = madd<FUSED>(v3[c], w3, tmp[c]); }
          for (int64_t c = 0; c < D; ++c) acc[c] += tmp[c] * a;
        }
      }
      std::memcpy(out + sq * D, acc, sizeof(T) * D);
    }
  }
  delete[] acc;
  delete[] tmp;
}

// Backward over flattened (b, h) units [begin, end): every unit owns the
// slice grad_value[b, :, h, :], so units can run concurrently without atomics.
// Any of grad_value / grad_loc / grad_attn may be null (not requested);
// grad_value must be zero-initialised by the caller.
template <typename T, bool FUSED>
void backward_range(const T* __restrict value, const int64_t* shapes, const int64_t* starts,
                    const T* __restrict loc, const T* __restrict attn,
                    const T* __restrict grad_out, T* __restrict grad_value,
                    T* __restrict grad_loc, T* __restrict grad_attn, Dims d,
                    int64_t begin, int64_t end) {
  const int64_t D = d.D, Hh = d.Hh, LP = d.L * d.P;
  const bool need_coef = grad_loc != nullptr || grad_attn != nullptr;
  T* zeros = new T[D];
  T* ga = new T[D];
  for (int64_t c = 0; c < D; ++c) zeros[c] = T(0);
  for (int64_t bh = begin; bh < end; ++bh) {
    const int64_t b = bh / Hh, h = bh % Hh;
    for (int64_t q = 0; q < d.Q; ++q) {
      const int64_t sq = (b * d.Q + q) * Hh + h;
      const T* lp = loc + sq * LP * 2;
      const T* ap = attn + sq * LP;
      const T* g = grad_out + sq * D;
      for (int64_t l = 0; l < d.L; ++l) {
        const int64_t Hl = shapes[2 * l], Wl = shapes[2 * l + 1];
        const int64_t off = ((b * d.K + starts[l]) * Hh + h) * D;
        const T* vbase = value + off;
        T* gvbase = grad_value ? grad_value + off : nullptr;
        for (int64_t p = 0; p < d.P; ++p) {
          const int64_t i = l * d.P + p;
          Bilinear<T> bl;
          if (!bilinear_setup(lp[2 * i], lp[2 * i + 1], Hl, Wl, d.fused, bl)) {
            if (grad_loc) { grad_loc[(sq * LP + i) * 2] = T(0); grad_loc[(sq * LP + i) * 2 + 1] = T(0); }
            if (grad_attn) grad_attn[sq * LP + i] = T(0);
            continue;
          }
          const T a = ap[i];
          // gradient reaching the sampled value: grad_out * attention weight (rounded
          // once, as in the fallback's autograd)
          for (int64_t c = 0; c < D; ++c) ga[c] = g[c] * a;
          const T* v[4];
          for (int k = 0; k < 4; ++k) v[k] = bl.ok[k] ? vbase + bl.row[k] * Hh * D : zeros;
          if (gvbase) {
            for (int k = 0; k < 4; ++k) {
              if (!bl.ok[k]) continue;
              T* gv = gvbase + bl.row[k] * Hh * D;
              const T wk = bl.wgt[k];
              for (int64_t c = 0; c < D; ++c) gv[c] += wk * ga[c];
            }
          }
          if (need_coef) {
            // interpolated_c as in the forward; d interp / dx = (ne-nw)*s + (se-sw)*n,
            // d interp / dy = (sw-nw)*e + (se-ne)*w  (pixel units), accumulated over
            // channels in order, like ATen's grid_sample backward.
            T s_attn = T(0), s_x = T(0), s_y = T(0);
            const T w0 = bl.wgt[0], w1 = bl.wgt[1], w2 = bl.wgt[2], w3 = bl.wgt[3];
            const T* v0 = v[0]; const T* v1 = v[1]; const T* v2 = v[2]; const T* v3 = v[3];
            for (int64_t c = 0; c < D; ++c) {
              T interp = madd<FUSED>(v0[c], w0, v1[c] * w1);
              interp = madd<FUSED>(v2[c], w2, interp);
              interp = madd<FUSED>(v3[c], w3, interp);
              const T dx = madd<FUSED>(v1[c] - v0[c], bl.s, (v3[c] - v2[c]) * bl.n);
              const T dy = madd<FUSED>(v2[c] - v0[c], bl.e, (v3[c] - v1[c]) * bl.w);
              s_attn += interp * g[c];
              s_x = madd<FUSED>(dx, ga[c], s_x);
              s_y = madd<FUSED>(dy, ga[c], s_y);
            }
            if (grad_attn) grad_attn[sq * LP + i] = s_attn;
            if (grad_loc) {
              // x = (2 loc - 1 + 1) * W/2 - 0.5: dx/dloc = W (= 2 * W/2, exact scaling)
              grad_loc[(sq * LP + i) * 2] = s_x * static_cast<T>(Wl);
              grad_loc[(sq * LP + i) * 2 + 1] = s_y * static_cast<T>(Hl);
            }
          }
        }
      }
    }
  }
  delete[] zeros;
  delete[] ga;
}

}  // namespace

extern "C" {

int monogae_msda_abi_version() { return 3; }

#define MONOGAE_MSDA_EXPORT(SUFFIX, T)                                                      \
  void monogae_msda_forward_##SUFFIX(const T* value, const int64_t* shapes,                 \
                                     const int64_t* starts, const T* loc, const T* attn,    \
                                     T* out, int64_t B, int64_t K, int64_t Hh, int64_t D,   \
                                     int64_t Q, int64_t L, int64_t P, int64_t flags,        \
                                     int64_t begin, int64_t end) {                          \
    const Dims d{B, K, Hh, D, Q, L, P, (flags & 1) != 0};                                   \
    if (d.fused)                                                                            \
      forward_range<T, true>(value, shapes, starts, loc, attn, out, d, begin, end);         \
    else                                                                                    \
      forward_range<T, false>(value, shapes, starts, loc, attn, out, d, begin, end);        \
  }                                                                                         \
  void monogae_msda_backward_##SUFFIX(const T* value, const int64_t* shapes,                \
                                      const int64_t* starts, const T* loc, const T* attn,   \
                                      const T* grad_out, T* grad_value, T* grad_loc,        \
                                      T* grad_attn, int64_t B, int64_t K, int64_t Hh,       \
                                      int64_t D, int64_t Q, int64_t L, int64_t P,           \
                                      int64_t flags, int64_t begin, int64_t end) {          \
    const Dims d{B, K, Hh, D, Q, L, P, (flags & 1) != 0};                                   \
    if (d.fused)                                                                            \
      backward_range<T, true>(value, shapes, starts, loc, attn, grad_out, grad_value,       \
                              grad_loc, grad_attn, d, begin, end);                          \
    else                                                                                    \
      backward_range<T, false>(value, shapes, starts, loc, attn, grad_out, grad_value,      \
                               grad_loc, grad_attn, d, begin, end);                         \
  }

MONOGAE_MSDA_EXPORT(f32, float)
MONOGAE_MSDA_EXPORT(f64, double)

#ifdef _OPENMP
int monogae_msda_openmp() { return 1; }

// [0, total) split into one contiguous range per thread of the OpenMP team.
#define MONOGAE_MSDA_OMP_RANGES(CALL)                                               \
  _Pragma("omp parallel") {                                                         \
    const int64_t n_ = omp_get_num_threads(), t_ = omp_get_thread_num();           \
    const int64_t begin = total * t_ / n_, end = total * (t_ + 1) / n_;            \
    if (end > begin) CALL;                                                          \
  }

#define MONOGAE_MSDA_EXPORT_OMP(SUFFIX, T)                                                  \
  void monogae_msda_forward_omp_##SUFFIX(const T* value, const int64_t* shapes,             \
                                         const int64_t* starts, const T* loc,               \
                                         const T* attn, T* out, int64_t B, int64_t K,       \
                                         int64_t Hh, int64_t D, int64_t Q, int64_t L,       \
                                         int64_t P, int64_t flags, int64_t total) {         \
    MONOGAE_MSDA_OMP_RANGES(monogae_msda_forward_##SUFFIX(                                  \
        value, shapes, starts, loc, attn, out, B, K, Hh, D, Q, L, P, flags, begin, end))    \
  }                                                                                         \
  void monogae_msda_backward_omp_##SUFFIX(const T* value, const int64_t* shapes,            \
                                          const int64_t* starts, const T* loc,              \
                                          const T* attn, const T* grad_out, T* grad_value,  \
                                          T* grad_loc, T* grad_attn, int64_t B, int64_t K,  \
                                          int64_t Hh, int64_t D, int64_t Q, int64_t L,      \
                                          int64_t P, int64_t flags, int64_t total) {        \
    MONOGAE_MSDA_OMP_RANGES(monogae_msda_backward_##SUFFIX(                                 \
        value, shapes, starts, loc, attn, grad_out, grad_value, grad_loc, grad_attn, B, K,  \
        Hh, D, Q, L, P, flags, begin, end))                                                 \
  }

MONOGAE_MSDA_EXPORT_OMP(f32, float)
MONOGAE_MSDA_EXPORT_OMP(f64, double)
#else
int monogae_msda_openmp() { return 0; }
#endif

}  // extern "C"
