// Transposes of the span-polynomial tangent maps, as XLA FFI handlers for the CPU.
//
// aortaiga evaluates a curve from per-span Taylor coefficients: with span index s_m and local
// offset t_m = u_m - centres[s_m] of parameter u_m, the d-th derivative of the curve is
//
//     y[m, d, f] = sum_k W[m, d, k] c[s_m, k F + f],   W[m, d, k] = k! / (k - d)! t_m^(k - d)
//
// (0 for k < d).  The map c -> y is linear; its transpose, which reverse-mode differentiation
// needs for the gradient with respect to the control points, is
//
//     cbar[r, k F + f] = sum_{m : s_m = r} sum_d W[m, d, k] ybar[m, d, f]        (span_moments)
//
// a scatter-add of (p + 1) F values per parameter into a small table.  For a rational curve
// (homogeneous coefficients, F = dim + 1, points x = A / w) the tangent of the points is
// (dA - x dw) / w, and its transpose is span_moments of (ybar / w, -(x . ybar) / w)
// (rational_moments).
//
// XLA:CPU emits a scatter as one serial loop with index arithmetic and a bounds check per
// element, after the span lookup has written s and t to memory.  These handlers make one pass
// over u and ybar: they find each span with the same operations as
// aortaiga.splines.basis.lookup_spans (so the spans are the XLA code's, bit for bit), form the
// powers of t_m once (and, for rational_moments, A and w by Horner's rule from the table), and
// add into the table row, which stays in L1.  Parts of the parameter range go to XLA's
// intra-op thread pool, each with its own partial table, summed in part order afterwards (so
// the result does not depend on thread timing).
//
// Python side: aortaiga/splines/span_ops.py (the primitives, and the XLA code the tests
// compare these handlers with).  Operands, after the cotangent: [coeffs f64 [ns, (p + 1) F],
// rational only], u f64 [M] (wrapped into the domain of a periodic curve), table s32 [K],
// breaks f64 [ns + 1], centres f64 [ns], lo f64 [], scale f64 []; attributes degree = p and
// n_steps.  span_moments: ybar f64 [M, D, F] (D = nd + 1); rational_moments: ybar f64
// [M, dim].  Result f64 [ns, (p + 1) F].

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <memory>
#include <optional>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

#if defined(__GNUC__) || defined(__clang__)
#define AORTAIGA_PREFETCH(p) __builtin_prefetch(p)
#elif defined(_MSC_VER) && (defined(_M_X64) || defined(_M_IX86))
#include <xmmintrin.h>
#define AORTAIGA_PREFETCH(p) _mm_prefetch(reinterpret_cast<const char*>(p), _MM_HINT_T0)
#else
#define AORTAIGA_PREFETCH(p) ((void)0)
#endif

namespace ffi = xla::ffi;

namespace {

// Parameters per part below which one thread does all the work (a task costs microseconds).
constexpr int64_t kParamsPerPart = 1 << 16;
constexpr int64_t kMaxParts = 16;

struct Lookup {
  const int32_t* table;
  int64_t n_bins;
  const double* breaks;
  const double* centres;
  int64_t ns;
  double lo, scale;
  int64_t n_steps;

  // lookup_spans(): bin = clip(floor((u - lo) * scale), 0, K - 1), s = table[bin], then
  // n_steps corrections s = min(s + (u >= breaks[s + 1]), ns - 1).  A NaN bin becomes 0, as
  // XLA converts NaN to integer 0.
  inline int32_t span(double u) const {
    const double x = std::floor((u - lo) * scale);
    const double last = static_cast<double>(n_bins - 1);
    const int64_t bin = x > 0.0 ? (x < last ? static_cast<int64_t>(x) : n_bins - 1) : 0;
    int32_t s = table[bin];
    for (int64_t i = 0; i < n_steps; ++i) {
      s = std::min<int32_t>(s + (u >= breaks[s + 1] ? 1 : 0), static_cast<int32_t>(ns - 1));
    }
    return s;
  }
};

// The loops stream u and ybar once. On the development VM the hardware prefetcher did not
// keep up with these streams next to the scattered table updates: software prefetch
// kPrefetch parameters ahead, once per 8 parameters (one cache line of u), took the fast
// loop from 8.4-8.7 to 4.1-4.4 ms per 10^6 parameters on one thread (distances 32 and 128
// were slower or no better).
constexpr int64_t kPrefetch = 64;

inline void prefetch_ahead(const double* u, const double* ybar, int64_t m, int64_t hi,
                           int64_t row_len) {
  const int64_t ahead = m + kPrefetch;
  if ((m & 7) != 0 || ahead >= hi) return;
  AORTAIGA_PREFETCH(u + ahead);
  const double* y = ybar + ahead * row_len;
  for (int64_t j = 0; j < row_len; ++j) AORTAIGA_PREFETCH(y + 8 * j);  // 8 rows of row_len
}

// The loops below are written once over a Shape: FixedShape<P, D, F> has compile-time
// degree, derivative count and width (the common cases, fully unrolled), RuntimeShape any.
// Each provides p, d_count, f_count, scratch rows pows[p + 1], a[F], upd[F], and
// perm(k, d) = k! / (k - d)!.
template <int P, int D, int F>
struct FixedShape {
  static constexpr int64_t p = P, d_count = D, f_count = F;
  double pows[P + 1], a[F], upd[F];
  static constexpr double perm(int64_t k, int64_t d) {
    return d == 0 ? 1.0 : static_cast<double>(k) * perm(k - 1, d - 1);
  }
};

struct RuntimeShape {
  int64_t p, d_count, f_count;
  std::vector<double> buf, perms;
  double *pows, *a, *upd;
  RuntimeShape(int64_t p_, int64_t d_, int64_t f_)
      : p(p_), d_count(d_), f_count(f_), buf(p_ + 1 + 2 * f_), perms((p_ + 1) * d_, 0.0) {
    pows = buf.data();
    a = pows + p + 1;
    upd = a + f_count;
    for (int64_t k = 0; k <= p; ++k) {
      for (int64_t d = 0; d < d_count && d <= k; ++d) {
        double v = 1.0;
        for (int64_t j = 0; j < d; ++j) v *= static_cast<double>(k - j);
        perms[k * d_count + d] = v;
      }
    }
  }
  double perm(int64_t k, int64_t d) const { return perms[k * d_count + d]; }
};

// span_moments: row[k F + f] += sum_d W[d, k] ybar[m, d, f].
template <typename Shape>
void moments_rows(Shape& sh, const Lookup& lk, const double* u, const double* ybar,
                  const double*, int64_t lo, int64_t hi, double* table) {
  const int64_t p = sh.p, nd1 = sh.d_count, f_count = sh.f_count, w = (p + 1) * f_count;
  for (int64_t m = lo; m < hi; ++m) {
    prefetch_ahead(u, ybar, m, hi, nd1 * f_count);
    const int32_t r = lk.span(u[m]);
    double* row = table + static_cast<int64_t>(r) * w;
    const double* y = ybar + m * nd1 * f_count;
    const double tm = u[m] - lk.centres[r];
    if (nd1 == 1) {  // values only (a compile-time branch for FixedShape): a running power
      double pw = 1.0;
      for (int64_t k = 0; k <= p; ++k) {
        for (int64_t f = 0; f < f_count; ++f) row[k * f_count + f] += pw * y[f];
        pw *= tm;
      }
      continue;
    }
    sh.pows[0] = 1.0;
    for (int64_t k = 1; k <= p; ++k) sh.pows[k] = sh.pows[k - 1] * tm;
    for (int64_t k = 0; k <= p; ++k) {
      for (int64_t d = 0; d < nd1 && d <= k; ++d) {
        const double c = sh.perm(k, d) * sh.pows[k - d];
        const double* yd = y + d * f_count;
        for (int64_t f = 0; f < f_count; ++f) row[k * f_count + f] += c * yd[f];
      }
    }
  }
}

// rational_moments: A and w by Horner's rule from the row of the span (F = dim + 1), then
// the update rows of (ybar / w, -(x . ybar) / w).
template <typename Shape>
void rational_rows(Shape& sh, const Lookup& lk, const double* u, const double* ybar,
                   const double* coeffs, int64_t lo, int64_t hi, double* table) {
  const int64_t p = sh.p, f_count = sh.f_count, dim = f_count - 1, w = (p + 1) * f_count;
  double* a = sh.a;
  double* upd = sh.upd;
  for (int64_t m = lo; m < hi; ++m) {
    prefetch_ahead(u, ybar, m, hi, dim);
    const int32_t r = lk.span(u[m]);
    const double* c = coeffs + static_cast<int64_t>(r) * w;
    double* row = table + static_cast<int64_t>(r) * w;
    const double tm = u[m] - lk.centres[r];
    for (int64_t f = 0; f < f_count; ++f) a[f] = c[p * f_count + f];
    for (int64_t k = p - 1; k >= 0; --k) {
      for (int64_t f = 0; f < f_count; ++f) a[f] = a[f] * tm + c[k * f_count + f];
    }
    const double inv_w = 1.0 / a[dim];
    const double* y = ybar + m * dim;
    double dot = 0.0;
    for (int64_t f = 0; f < dim; ++f) {
      upd[f] = y[f] * inv_w;
      dot += (a[f] * inv_w) * y[f];
    }
    upd[dim] = -dot * inv_w;
    double pw = 1.0;
    for (int64_t k = 0; k <= p; ++k) {
      for (int64_t f = 0; f < f_count; ++f) row[k * f_count + f] += pw * upd[f];
      pw *= tm;
    }
  }
}

template <int P, int F>
void moments_fixed(const Lookup& lk, const double* u, const double* ybar, const double* c,
                   int64_t lo, int64_t hi, double* table) {
  FixedShape<P, 1, F> sh;
  moments_rows(sh, lk, u, ybar, c, lo, hi, table);
}

template <int P, int DIM>
void rational_fixed(const Lookup& lk, const double* u, const double* ybar, const double* c,
                    int64_t lo, int64_t hi, double* table) {
  FixedShape<P, 1, DIM + 1> sh;
  rational_rows(sh, lk, u, ybar, c, lo, hi, table);
}

using RowsFn = void (*)(const Lookup&, const double*, const double*, const double*, int64_t,
                        int64_t, double*);

template <int P, int F>
struct MomentsK {
  static constexpr RowsFn fn = &moments_fixed<P, F>;
};
template <int P, int D>
struct RationalK {
  static constexpr RowsFn fn = &rational_fixed<P, D>;
};

// The unrolled loop for (p, width) if it is one of the common ones, else nullptr.
template <template <int, int> class K, int P>
RowsFn for_width(int64_t width) {
  switch (width) {
    case 1: return K<P, 1>::fn;
    case 2: return K<P, 2>::fn;
    case 3: return K<P, 3>::fn;
    case 4: return K<P, 4>::fn;
    default: return nullptr;
  }
}

template <template <int, int> class K>
RowsFn unrolled(int64_t p, int64_t width) {
  switch (p) {
    case 1: return for_width<K, 1>(width);
    case 2: return for_width<K, 2>(width);
    case 3: return for_width<K, 3>(width);
    case 4: return for_width<K, 4>(width);
    case 5: return for_width<K, 5>(width);
    default: return nullptr;
  }
}

// Runs run(lo, hi, table_of_part) over parts of [0, m_count) and sums the parts' tables into
// `table` (n_table values, already zero) in part order: the result depends on the number of
// parts (a function of M and of the pool's size), never on which thread ran which part.
// XLA's intra-op pool runs parts while this thread claims parts too, so the call finishes
// even if no pool thread ever gets to a task (the caller may itself be a pool thread). Tasks
// that start after every part is claimed do nothing; the shared state lives as long as the
// last task.
template <typename Run>
void run_in_parts(ffi::ThreadPool& pool, int64_t m_count, int64_t n_table, double* table,
                  Run run) {
  const int64_t n_pool = std::clamp<int64_t>(pool.num_threads(), 1, kMaxParts);
  const int64_t n_parts = std::clamp<int64_t>(m_count / kParamsPerPart, 1, n_pool);
  if (n_parts == 1) {
    run(0, m_count, table);
    return;
  }
  struct State {
    std::atomic<int64_t> next{0}, done{0};
    std::vector<double> partial;
  };
  auto state = std::make_shared<State>();
  state->partial.assign(static_cast<size_t>(n_parts - 1) * n_table, 0.0);
  const int64_t step = (m_count + n_parts - 1) / n_parts;
  auto work = [state, run, n_parts, step, m_count, n_table, table] {
    for (int64_t i; (i = state->next.fetch_add(1)) < n_parts;) {
      const int64_t lo = std::min(m_count, i * step), hi = std::min(m_count, lo + step);
      run(lo, hi, i == 0 ? table : state->partial.data() + (i - 1) * n_table);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  for (int64_t i = 1; i < n_parts; ++i) pool.Schedule([work] { work(); });
  work();
  while (state->done.load(std::memory_order_acquire) < n_parts) std::this_thread::yield();
  for (int64_t i = 0; i < n_parts - 1; ++i) {
    const double* src = state->partial.data() + i * n_table;
    for (int64_t j = 0; j < n_table; ++j) table[j] += src[j];
  }
}

// Checks the lookup operands against a result of [ns, w]; returns the lookup.
std::optional<Lookup> lookup_of(ffi::Buffer<ffi::S32>& bins, ffi::Buffer<ffi::F64>& breaks,
                                ffi::Buffer<ffi::F64>& centres, ffi::Buffer<ffi::F64>& lo,
                                ffi::Buffer<ffi::F64>& scale, int64_t ns, int64_t n_steps) {
  if (bins.dimensions().size() != 1 || breaks.dimensions().size() != 1 ||
      centres.dimensions().size() != 1 || lo.element_count() != 1 ||
      scale.element_count() != 1 || bins.dimensions()[0] < 1 || ns < 1 ||
      centres.dimensions()[0] != ns || breaks.dimensions()[0] != ns + 1 || n_steps < 0) {
    return std::nullopt;
  }
  return Lookup{bins.typed_data(), bins.dimensions()[0], breaks.typed_data(),
                centres.typed_data(), ns, *lo.typed_data(), *scale.typed_data(), n_steps};
}

ffi::Error span_moments_impl(ffi::ThreadPool pool, ffi::Buffer<ffi::F64> ybar,
                             ffi::Buffer<ffi::F64> u, ffi::Buffer<ffi::S32> bins,
                             ffi::Buffer<ffi::F64> breaks, ffi::Buffer<ffi::F64> centres,
                             ffi::Buffer<ffi::F64> lo, ffi::Buffer<ffi::F64> scale,
                             ffi::ResultBuffer<ffi::F64> out, int64_t degree, int64_t n_steps) {
  const auto yd = ybar.dimensions();
  const auto od = out->dimensions();
  if (yd.size() != 3 || u.dimensions().size() != 1 || od.size() != 2 || degree < 0 ||
      yd[0] != u.dimensions()[0] || od[1] != (degree + 1) * yd[2]) {
    return ffi::Error::InvalidArgument("span_moments: inconsistent operand shapes");
  }
  const auto lk = lookup_of(bins, breaks, centres, lo, scale, od[0], n_steps);
  if (!lk) return ffi::Error::InvalidArgument("span_moments: inconsistent span lookup");
  const int64_t m_count = yd[0], d_count = yd[1], f_count = yd[2], n_table = od[0] * od[1];
  double* table = out->typed_data();
  std::fill(table, table + n_table, 0.0);
  if (m_count == 0 || n_table == 0) return ffi::Error::Success();
  const RowsFn fast = d_count == 1 ? unrolled<MomentsK>(degree, f_count) : nullptr;
  const Lookup look = *lk;
  const double* u_data = u.typed_data();
  const double* y_data = ybar.typed_data();
  run_in_parts(pool, m_count, n_table, table, [=](int64_t a, int64_t b, double* dst) {
    if (fast != nullptr) {
      fast(look, u_data, y_data, nullptr, a, b, dst);
    } else {
      RuntimeShape sh(degree, d_count, f_count);
      moments_rows(sh, look, u_data, y_data, nullptr, a, b, dst);
    }
  });
  return ffi::Error::Success();
}

ffi::Error rational_moments_impl(ffi::ThreadPool pool, ffi::Buffer<ffi::F64> ybar,
                                 ffi::Buffer<ffi::F64> coeffs, ffi::Buffer<ffi::F64> u,
                                 ffi::Buffer<ffi::S32> bins, ffi::Buffer<ffi::F64> breaks,
                                 ffi::Buffer<ffi::F64> centres, ffi::Buffer<ffi::F64> lo,
                                 ffi::Buffer<ffi::F64> scale, ffi::ResultBuffer<ffi::F64> out,
                                 int64_t degree, int64_t n_steps) {
  const auto yd = ybar.dimensions();
  const auto cd = coeffs.dimensions();
  const auto od = out->dimensions();
  if (yd.size() != 2 || cd.size() != 2 || u.dimensions().size() != 1 || od.size() != 2 ||
      degree < 0 || yd[0] != u.dimensions()[0] || od[0] != cd[0] || od[1] != cd[1] ||
      od[1] != (degree + 1) * (yd[1] + 1)) {
    return ffi::Error::InvalidArgument("rational_moments: inconsistent operand shapes");
  }
  const auto lk = lookup_of(bins, breaks, centres, lo, scale, od[0], n_steps);
  if (!lk) return ffi::Error::InvalidArgument("rational_moments: inconsistent span lookup");
  const int64_t m_count = yd[0], dim = yd[1], n_table = od[0] * od[1];
  double* table = out->typed_data();
  std::fill(table, table + n_table, 0.0);
  if (m_count == 0 || n_table == 0) return ffi::Error::Success();
  const RowsFn fast = unrolled<RationalK>(degree, dim);
  const Lookup look = *lk;
  const double* u_data = u.typed_data();
  const double* y_data = ybar.typed_data();
  const double* c_data = coeffs.typed_data();
  run_in_parts(pool, m_count, n_table, table, [=](int64_t a, int64_t b, double* dst) {
    if (fast != nullptr) {
      fast(look, u_data, y_data, c_data, a, b, dst);
    } else {
      RuntimeShape sh(degree, 1, dim + 1);
      rational_rows(sh, look, u_data, y_data, c_data, a, b, dst);
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(AortaigaSpanMoments, span_moments_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // ybar
                                  .Arg<ffi::Buffer<ffi::F64>>()  // u
                                  .Arg<ffi::Buffer<ffi::S32>>()  // lookup table (bins)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // breaks
                                  .Arg<ffi::Buffer<ffi::F64>>()  // centres
                                  .Arg<ffi::Buffer<ffi::F64>>()  // lo
                                  .Arg<ffi::Buffer<ffi::F64>>()  // scale
                                  .Ret<ffi::Buffer<ffi::F64>>()  // cbar
                                  .Attr<int64_t>("degree")
                                  .Attr<int64_t>("n_steps"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(AortaigaRationalMoments, rational_moments_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // ybar (points)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // coeffs (homogeneous)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // u
                                  .Arg<ffi::Buffer<ffi::S32>>()  // lookup table (bins)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // breaks
                                  .Arg<ffi::Buffer<ffi::F64>>()  // centres
                                  .Arg<ffi::Buffer<ffi::F64>>()  // lo
                                  .Arg<ffi::Buffer<ffi::F64>>()  // scale
                                  .Ret<ffi::Buffer<ffi::F64>>()  // cbar
                                  .Attr<int64_t>("degree")
                                  .Attr<int64_t>("n_steps"));

// --- the Python module: hands the handlers to jax.ffi.register_ffi_target -----------------

static PyObject* span_moments_capsule(PyObject*, PyObject*) {
  return PyCapsule_New(reinterpret_cast<void*>(&AortaigaSpanMoments), nullptr, nullptr);
}

static PyObject* rational_moments_capsule(PyObject*, PyObject*) {
  return PyCapsule_New(reinterpret_cast<void*>(&AortaigaRationalMoments), nullptr, nullptr);
}

static PyMethodDef kMethods[] = {
    {"span_moments", span_moments_capsule, METH_NOARGS,
     "PyCapsule of the XLA FFI handler of span_moments (CPU)."},
    {"rational_moments", rational_moments_capsule, METH_NOARGS,
     "PyCapsule of the XLA FFI handler of rational_moments (CPU)."},
    {nullptr, nullptr, 0, nullptr},
};

static PyModuleDef kModule = {
    PyModuleDef_HEAD_INIT, "_span_kernels",
    "CPU kernels of aortaiga.splines as XLA FFI handlers (see span_moments.cc).", -1, kMethods,
};

// The jaxlib whose XLA FFI headers this was compiled against (setup.py passes it): an FFI
// handler may register with that jaxlib or a newer one, not an older one.
#ifndef AORTAIGA_JAXLIB_VERSION
#define AORTAIGA_JAXLIB_VERSION "unknown"
#endif

PyMODINIT_FUNC PyInit__span_kernels(void) {
  PyObject* module = PyModule_Create(&kModule);
  if (module != nullptr &&
      PyModule_AddStringConstant(module, "built_with_jaxlib", AORTAIGA_JAXLIB_VERSION) < 0) {
    Py_DECREF(module);
    return nullptr;
  }
  return module;
}
