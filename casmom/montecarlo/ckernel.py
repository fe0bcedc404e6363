"""The compiled Monte Carlo kernel: C emitted from the SX instruction list, via ctypes.

Why C.  The numpy lowering ([`_lower`][casmom._lower]) pays one ufunc call per SX operation
on arrays of thousands of paths, plus numpy's normal generator; on the paper's case the
normal variates alone cost more than the arithmetic.  Here the scheme's step, written
once as an SX expression ([`_mc_schemes`][casmom._mc_schemes]), is translated instruction by
instruction into C (`emit_c`): path-independent instructions (parameters, time,
step size) run once per step, the rest as straight-line code in a loop over paths and
steps that also draws its own normals (`casmom.montecarlo.rng`: SeedSequence-seeded
xoshiro256++ bits in 8 vector lanes, ziggurat normals with a vector fast path) and reduces
each block of paths to its moments.  One ctypes call
(``mc_interval``) advances a chunk of blocks over one output interval and, block by block
while the block is in cache, checks finiteness, evaluates the invariants and reduces the
block (count, mean, co-moment sums); numpy only merges the blocks.  ctypes releases the
GIL, so ``workers`` threads run chunks in parallel.

Parameters are a runtime input, so one compiled library serves every parameter value of
a model; libraries are cached on disk by the hash of their source
(``$CASMOM_CACHE_DIR``, else ``$XDG_CACHE_HOME/casmom`` or ``~/.cache/casmom``).
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ..algebra.sxgraph import instructions, op_name, sx_function
from ..codegen.compiler import CompileError, CompilerNotFoundError, find_compiler, shared_library
from .lower import UnsupportedOperation
from .rng import STATE_WORDS, ziggurat_tables

__all__ = ["CKernel", "compiler", "CompilerUnavailable"]

_FLAGS = ("-O3", "-fPIC", "-shared", "-fvisibility=hidden", "-ffp-contract=off", "-fno-math-errno")


class CompilerUnavailable(RuntimeError):
    """No working C compiler: the numpy backend is used instead (or this is raised)."""


def compiler() -> list[str] | None:
    """The C compiler as an argument list ([`find_compiler`][casmom._compile.find_compiler]), or None."""
    try:
        return find_compiler()
    except CompilerNotFoundError:
        return None


_DRIVER = r"""
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#define EXPORT __attribute__((visibility("default")))

static const uint64_t ZK[256] = {%(k)s};
static const double ZW[256] = {%(w)s};
static const double ZF[256] = {%(f)s};
#define ZR %(r)s

/* xoshiro256++ (Blackman & Vigna) in 8 lanes, two 4-wide vectors; one scalar fallback lane
   for the ziggurat's rare slow path.  A block's state: SW words, word-major lanes
   (w * 8 + j), then the fallback's 4 words (casmom.montecarlo.rng). */
#define SW 36
typedef uint64_t v4u __attribute__((vector_size(32)));
typedef int64_t v4i __attribute__((vector_size(32)));
typedef double v4f __attribute__((vector_size(32)));
static inline uint64_t rotl64(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
static inline uint64_t xo_next(uint64_t *s) {
  const uint64_t r = rotl64(s[0] + s[3], 23) + s[0], t = s[1] << 17;
  s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl64(s[3], 45);
  return r;
}
static inline double xo_uniform(uint64_t *s) { return (double)(xo_next(s) >> 11) * (1.0 / 9007199254740992.0); }
/* 256-strip ziggurat (Marsaglia & Tsang 2000) whose first draw is u, further draws from the
   fallback lane f; tables from casmom.montecarlo.rng. */
static __attribute__((noinline)) double zig_slow(uint64_t u, uint64_t *f) {
  for (;;) {
    int i = (int)(u & 0xff);
    int neg = (int)((u >> 8) & 1u);
    uint64_t rabs = (u >> 9) & 0x000fffffffffffffULL;
    double x = (double)(int64_t)rabs * ZW[i];
    const double sgn = (double)(1 - 2 * neg);
    if (rabs < ZK[i]) return sgn * x;
    if (i == 0) {
      double a, b;
      do {
        a = -log1p(-xo_uniform(f)) / ZR;
        b = -log1p(-xo_uniform(f));
      } while (!(b + b > a * a));
      return sgn * (ZR + a);
    }
    if (ZF[i] + xo_uniform(f) * (ZF[i - 1] - ZF[i]) < exp(-0.5 * x * x)) return sgn * x;
    u = xo_next(f);
  }
}
#define ROTL4(x, k) (((x) << (k)) | ((x) >> (64 - (k))))
#define XO_STEP(u, a0, a1, a2, a3) do { (u) = ROTL4((a0) + (a3), 23) + (a0); const v4u t_ = (a1) << 17; \
    (a2) ^= (a0); (a3) ^= (a1); (a1) ^= (a2); (a0) ^= (a3); (a2) ^= t_; (a3) = ROTL4((a3), 45); } while (0)
/* n normals of one request into out: batch c = one number of each lane, number 8c + j from
   lane j, its surplus past n discarded.  The fast test (98.5%%) runs 4-wide; a rejected
   number goes to zig_slow in order.  Integer work and one exactly rounded product per
   number: the same bits with or without AVX2 (GATHER, VATTR pick the flavour). */
#define FILL_BODY \
  v4u a0, a1, a2, a3, b0, b1, b2, b3; \
  memcpy(&a0, st + 0, 32); memcpy(&b0, st + 4, 32); memcpy(&a1, st + 8, 32); memcpy(&b1, st + 12, 32); \
  memcpy(&a2, st + 16, 32); memcpy(&b2, st + 20, 32); memcpy(&a3, st + 24, 32); memcpy(&b3, st + 28, 32); \
  uint64_t *fb = st + 32; \
  const v4u m8 = {0xff, 0xff, 0xff, 0xff}, one = {1, 1, 1, 1}; \
  const v4u m52 = {0x000fffffffffffffULL, 0x000fffffffffffffULL, 0x000fffffffffffffULL, 0x000fffffffffffffULL}; \
  const v4u ex = {0x4330000000000000ULL, 0x4330000000000000ULL, 0x4330000000000000ULL, 0x4330000000000000ULL}; \
  const v4f two52 = {0x1p52, 0x1p52, 0x1p52, 0x1p52}; \
  for (int64_t q = 0; q < n; q += 8) { \
    v4u u[2]; double x[8]; v4i rej = {0, 0, 0, 0}; \
    XO_STEP(u[0], a0, a1, a2, a3); \
    XO_STEP(u[1], b0, b1, b2, b3); \
    for (int hh = 0; hh < 2; ++hh) { \
      const v4u idx = u[hh] & m8, rabs = (u[hh] >> 9) & m52; \
      v4f wv; v4i kv; GATHER(wv, kv, idx); \
      v4u bits = rabs | ex; v4f d; memcpy(&d, &bits, 32); d -= two52;  /* rabs exactly */ \
      v4f v = d * wv; v4u vb; memcpy(&vb, &v, 32); vb ^= ((u[hh] >> 8) & one) << 63; \
      memcpy(x + 4 * hh, &vb, 32); \
      rej |= (v4i)rabs >= kv; \
    } \
    const int64_t m = n - q < 8 ? n - q : 8; \
    if (REJ_ANY(rej)) \
      for (int j = 0; j < m; ++j) { \
        const uint64_t uu = u[j >> 2][j & 3]; \
        if (((uu >> 9) & 0x000fffffffffffffULL) >= ZK[uu & 0xff]) x[j] = zig_slow(uu, fb); \
      } \
    if (m == 8) memcpy(out + q, x, 64); else for (int j = 0; j < m; ++j) out[q + j] = x[j]; \
  } \
  memcpy(st + 0, &a0, 32); memcpy(st + 4, &b0, 32); memcpy(st + 8, &a1, 32); memcpy(st + 12, &b1, 32); \
  memcpy(st + 16, &a2, 32); memcpy(st + 20, &b2, 32); memcpy(st + 24, &a3, 32); memcpy(st + 28, &b3, 32);

typedef void (*fill_fn)(uint64_t *, int64_t, double *);
#define GATHER(wv, kv, idx) \
  do { for (int j_ = 0; j_ < 4; ++j_) { (wv)[j_] = ZW[(idx)[j_]]; (kv)[j_] = (int64_t)ZK[(idx)[j_]]; } } while (0)
#define REJ_ANY(r) ((r)[0] | (r)[1] | (r)[2] | (r)[3])
static void fill_normals_generic(uint64_t *st, int64_t n, double *out) { FILL_BODY }
#undef GATHER
#undef REJ_ANY
#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#endif
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__AVX2__)
#define MC_AVX2_CLONE 1
#define GATHER(wv, kv, idx) do { (wv) = (v4f)_mm256_i64gather_pd(ZW, (__m256i)(idx), 8); \
    (kv) = (v4i)_mm256_i64gather_epi64((const long long *)ZK, (__m256i)(idx), 8); } while (0)
#define REJ_ANY(r) (!_mm256_testz_si256((__m256i)(r), (__m256i)(r)))
__attribute__((target("avx2"))) static void fill_normals_avx2(uint64_t *st, int64_t n, double *out) { FILL_BODY }
#undef GATHER
#undef REJ_ANY
#endif
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__AVX512F__)
#define MC_AVX512_CLONE 1
/* The same algorithm with the 8 lanes in one 512-bit vector and the rejections as a mask. */
__attribute__((target("avx512f,avx512dq"))) static void fill_normals_avx512(uint64_t *st, int64_t n, double *out) {
  __m512i a0, a1, a2, a3;
  memcpy(&a0, st + 0, 64); memcpy(&a1, st + 8, 64); memcpy(&a2, st + 16, 64); memcpy(&a3, st + 24, 64);
  uint64_t *fb = st + 32;
  const __m512i m8 = _mm512_set1_epi64(0xff), m52 = _mm512_set1_epi64(0x000fffffffffffffLL);
  const __m512i ex = _mm512_set1_epi64(0x4330000000000000LL), one = _mm512_set1_epi64(1);
  const __m512d two52 = _mm512_set1_pd(0x1p52);
  for (int64_t q = 0; q < n; q += 8) {
    const __m512i u = _mm512_add_epi64(_mm512_rol_epi64(_mm512_add_epi64(a0, a3), 23), a0);
    const __m512i t = _mm512_slli_epi64(a1, 17);
    a2 = _mm512_xor_si512(a2, a0); a3 = _mm512_xor_si512(a3, a1); a1 = _mm512_xor_si512(a1, a2);
    a0 = _mm512_xor_si512(a0, a3); a2 = _mm512_xor_si512(a2, t); a3 = _mm512_rol_epi64(a3, 45);
    const __m512i idx = _mm512_and_si512(u, m8), rabs = _mm512_and_si512(_mm512_srli_epi64(u, 9), m52);
    const __m512d wv = _mm512_i64gather_pd(idx, ZW, 8);
    const __m512i kv = _mm512_i64gather_epi64(idx, (const long long *)ZK, 8);
    const __m512d d = _mm512_sub_pd(_mm512_castsi512_pd(_mm512_or_si512(rabs, ex)), two52);
    const __m512i vb = _mm512_xor_si512(_mm512_castpd_si512(_mm512_mul_pd(d, wv)),
                                        _mm512_slli_epi64(_mm512_and_si512(_mm512_srli_epi64(u, 8), one), 63));
    const __mmask8 rej = _mm512_cmpge_epi64_mask(rabs, kv);
    const int64_t m = n - q < 8 ? n - q : 8;
    if (m == 8) _mm512_storeu_si512(out + q, vb);
    else { double x[8]; memcpy(x, &vb, 64); for (int j = 0; j < m; ++j) out[q + j] = x[j]; }
    if (rej) {
      uint64_t uu[8]; memcpy(uu, &u, 64);
      for (int j = 0; j < m; ++j) if ((rej >> j) & 1) out[q + j] = zig_slow(uu[j], fb);
    }
  }
  memcpy(st + 0, &a0, 64); memcpy(st + 8, &a1, 64); memcpy(st + 16, &a2, 64); memcpy(st + 24, &a3, 64);
}
#endif
/* flavour 0: portable, 1: AVX2, 2: AVX-512; NULL when this CPU (or build) has not got it. */
static fill_fn fill_flavour(int flavour) {
  if (flavour == 0) return fill_normals_generic;
#ifdef MC_AVX2_CLONE
  if (flavour == 1 && __builtin_cpu_supports("avx2")) return fill_normals_avx2;
#endif
#ifdef MC_AVX512_CLONE
  if (flavour == 2 && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512dq"))
    return fill_normals_avx512;
#endif
  return NULL;
}
static fill_fn pick_fill(void) {
  for (int f = 2; f > 0; --f) { fill_fn fn = fill_flavour(f); if (fn) return fn; }
  return fill_normals_generic;
}

/* Raw bits of one request: number 8c + j from lane j (for tests). */
EXPORT void mc_raw(uint64_t *st, int64_t count, uint64_t *out) {
  uint64_t s[8][4];
  for (int j = 0; j < 8; ++j) for (int w = 0; w < 4; ++w) s[j][w] = st[w * 8 + j];
  for (int64_t q = 0; q < count; q += 8)
    for (int j = 0; j < 8; ++j) { uint64_t r = xo_next(s[j]); if (q + j < count) out[q + j] = r; }
  for (int j = 0; j < 8; ++j) for (int w = 0; w < 4; ++w) st[w * 8 + j] = s[j][w];
}

EXPORT void mc_normals(uint64_t *state, int64_t count, double *out) { pick_fill()(state, count, out); }
EXPORT int mc_normals_flavour(uint64_t *state, int64_t count, double *out, int64_t flavour) {
  fill_fn fn = fill_flavour((int)flavour);
  if (!fn) return 1;
  fn(state, count, out);
  return 0;
}

#define NX %(nx)d
#define NXI %(nxi)d

/* X (n, nb, L): X0 = mean0 + C0 z, z the block's first n*L normals (row-major (n, L)). */
EXPORT int mc_init(int64_t nb, int64_t L, double *X, uint64_t *states, const double *mean0, const double *C0) {
  const int64_t P = nb * L;
  double *z = (double *)malloc(sizeof(double) * NX * L);
  if (!z) return 1;
  const fill_fn fill = pick_fill();
  for (int64_t b = 0; b < nb; ++b) {
    fill(states + SW * b, NX * L, z);
    for (int64_t l = 0; l < L; ++l)
      for (int i = 0; i < NX; ++i) {
        double v = mean0[i];
        for (int c = 0; c < NX; ++c) if (C0[i * NX + c] != 0.0) v += C0[i * NX + c] * z[c * L + l];
        X[i * P + b * L + l] = v;
      }
  }
  free(z);
  return 0;
}

/* Advance block b of nb by nsteps steps of size h from t0.  Per step the NXI * L normals
   are drawn in row-major (NXI, L) order, then each path is stepped by the generated code
   (path-independent parts once per step).  z: NXI * L scratch. */
/* always_inline: as a call, the platen step ran 25%% slower. */
static inline __attribute__((always_inline)) void
advance_block(int64_t b, int64_t nb, int64_t L, int64_t nsteps, double t0, double h, double *X, uint64_t *states,
              const double *p, const double *Lf, double *z, fill_fn fill) {
  const int64_t P = nb * L;
  (void)P; (void)p; (void)Lf;
  uint64_t *g = states + SW * b;
  for (int64_t k = 0; k < nsteps; ++k) {
    if (NXI > 0) fill(g, NXI * L, z);
    const double t = t0 + (double)k * h;
    (void)t;
      %(step_pre)s
    for (int64_t l = 0; l < L; ++l) {
      const int64_t o = b * L + l;
        %(step_body)s
    }
  }
  (void)g;
}

/* Advance every path of nb blocks by nsteps steps of size h from t0. */
EXPORT int mc_advance(int64_t nb, int64_t L, int64_t nsteps, double t0, double h, double *X,
                      uint64_t *states, const double *p, const double *Lf) {
  double *z = (double *)malloc(sizeof(double) * (NXI > 0 ? NXI : 1) * L);
  if (!z) return 1;
  const fill_fn fill = pick_fill();
  for (int64_t b = 0; b < nb; ++b) advance_block(b, nb, L, nsteps, t0, h, X, states, p, Lf, z, fill);
  free(z);
  return 0;
}

/* One step of P paths at given draws z (NXI, P): the generated step, for tests. */
EXPORT void mc_step_eval(int64_t P, double t, double h, double *X, const double *z, const double *p,
                         const double *Lf) {
  const int64_t L = P, b = 0;
  (void)b; (void)t;
        %(step_pre)s
  for (int64_t l = 0; l < L; ++l) {
    const int64_t o = l;
          %(step_body)s
  }
}

#define NU %(nu)d
/* U[k * LU + l] = invariant k of path o = o0 + l of X (NX, P), for l < n. */
static inline __attribute__((always_inline)) void invariants_run(int64_t P, int64_t o0, int64_t n, int64_t LU,
                                                                 const double *X,
                                  const double *p, double *U) {
  (void)X; (void)p; (void)U; (void)P; (void)LU; (void)o0;
        %(inv_pre)s
  for (int64_t l = 0; l < n; ++l) {
    const int64_t o = o0 + l;
    (void)o;
      %(inv_body)s
  }
}

/* U (NU, P) = invariants(x, p) for each path of X (NX, P). */
EXPORT int mc_invariants(int64_t P, const double *X, const double *p, double *U) {
  invariants_run(P, 0, P, P, X, p, U);
  return 0;
}

/* One block: count, mean (d) and co-moment sums (M[r * mstride + k], r the order) of the
   rows[v] (L values each) over paths with ok[l]: two passes.  Sums run in 8 interleaved
   lanes (path l into lane l %% 8, the lanes added as ((0+1)+(2+3)) + ((4+5)+(6+7)), then
   the tail sequentially): a fixed order, the same as a scalar loop over the 8 lanes, and
   two independent addition chains per sum (one chain was latency-bound).
   Invalid paths contribute +0.0 (a bit mask, so a non-finite value never leaks in).
   For a diagonal pair z12 = z11 * y is z21 = z11 * x: summed once.  scratch: (d + 1) * L. */
#define SPAN 8  /* path l into lane l %% 8: lanes 0-3 and 4-7 in two 4-wide accumulators */
/* The lanes as two native 2-lane halves (SSE2, every x86-64; 4-wide generic vectors
   without AVX spill their accumulators to the stack) or, where the CPU has AVX, one
   4-lane vector (a clone compiled for AVX, picked at run time).  Each lane is an ordinary
   IEEE sum and there is no FMA (-ffp-contract=off; AVX has none), so both give the same
   bits. */
typedef double v2d __attribute__((vector_size(16)));
typedef int64_t v2l __attribute__((vector_size(16)));
typedef struct { v2d lo, hi; } q4;
static inline q4 q_ld(const double *a) { q4 v; memcpy(&v.lo, a, 16); memcpy(&v.hi, a + 2, 16); return v; }
static inline void q_st(double *a, q4 v) { memcpy(a, &v.lo, 16); memcpy(a + 2, &v.hi, 16); }
static inline q4 q_keep(q4 x, const int64_t *m) {
  v2l a, b; memcpy(&a, m, 16); memcpy(&b, m + 2, 16);
  q4 r = {(v2d)((v2l)x.lo & a), (v2d)((v2l)x.hi & b)}; return r;
}
static inline q4 q_mul(q4 x, q4 y) { q4 r = {x.lo * y.lo, x.hi * y.hi}; return r; }
static inline q4 q_sub1(q4 x, double m) { v2d m2 = {m, m}; q4 r = {x.lo - m2, x.hi - m2}; return r; }
#define Q_ADD(acc, x) do { (acc).lo += (x).lo; (acc).hi += (x).hi; } while (0)
static inline double lane_total(q4 a) { return (a.lo[0] + a.lo[1]) + (a.hi[0] + a.hi[1]); }

typedef void (*stats_fn)(int64_t, int64_t, const double *const *, const uint8_t *, int64_t, const int64_t *,
                         const int64_t *, double *, double *, double *, int64_t, double *);

#define QATTR
#define QNAME block_stats_sse2
#define Q4 q4
#define QZERO {{0.0, 0.0}, {0.0, 0.0}}
#define QLD q_ld
#define QST q_st
#define QKEEP q_keep
#define QMUL q_mul
#define QSUB1 q_sub1
#define QADD Q_ADD
#define QTOT lane_total
%(stats_fn)s
#undef QATTR
#undef QNAME
#undef Q4
#undef QZERO
#undef QLD
#undef QST
#undef QKEEP
#undef QMUL
#undef QSUB1
#undef QADD
#undef QTOT

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__AVX__)
#define MC_AVX_CLONE 1
#define AVXF __attribute__((target("avx")))
typedef double v4d __attribute__((vector_size(32)));
typedef int64_t v4l __attribute__((vector_size(32)));
static inline AVXF v4d a_ld(const double *a) { v4d v; memcpy(&v, a, 32); return v; }
static inline AVXF void a_st(double *a, v4d v) { memcpy(a, &v, 32); }
static inline AVXF v4d a_keep(v4d x, const int64_t *m) { v4l k; memcpy(&k, m, 32); return (v4d)((v4l)x & k); }
static inline AVXF v4d a_mul(v4d x, v4d y) { return x * y; }
static inline AVXF v4d a_sub1(v4d x, double m) { v4d m4 = {m, m, m, m}; return x - m4; }
#define A_ADD(acc, x) do { (acc) += (x); } while (0)
static inline AVXF double a_total(v4d a) { return (a[0] + a[1]) + (a[2] + a[3]); }
#define QATTR AVXF
#define QNAME block_stats_avx
#define Q4 v4d
#define QZERO {0.0, 0.0, 0.0, 0.0}
#define QLD a_ld
#define QST a_st
#define QKEEP a_keep
#define QMUL a_mul
#define QSUB1 a_sub1
#define QADD A_ADD
#define QTOT a_total
%(stats_fn)s
#endif

static stats_fn pick_stats(void) {
#ifdef MC_AVX_CLONE  /* libgcc's constructor has filled the CPU model by the time this runs */
  if (__builtin_cpu_supports("avx")) return block_stats_avx;
#endif
  return block_stats_sse2;
}

/* Per block of V (d, nb, L) over valid paths: count (nb), mean (nb, d), M (4, nb, npairs).
   flavour -1: the one picked for this CPU; 0: SSE2; 1: AVX (returns 2 if this CPU lacks it). */
EXPORT int mc_block_stats_flavour(int64_t nb, int64_t L, int64_t d, const double *V, const uint8_t *valid,
                                  int64_t npairs, const int64_t *I, const int64_t *J,
                                  double *count, double *mean, double *M, int64_t flavour) {
  const int64_t P = nb * L;
  stats_fn stats = pick_stats();
  if (flavour == 0) stats = block_stats_sse2;
  if (flavour == 1) {
#ifdef MC_AVX_CLONE
    if (!__builtin_cpu_supports("avx")) return 2;
    stats = block_stats_avx;
#else
    return 2;
#endif
  }
  double *scratch = (double *)malloc(sizeof(double) * (d + 1) * L + sizeof(double *) * d);
  if (!scratch) return 1;
  const double **rows = (const double **)(scratch + (d + 1) * L);
  for (int64_t b = 0; b < nb; ++b) {
    for (int64_t v = 0; v < d; ++v) rows[v] = V + v * P + b * L;
    stats(L, d, rows, valid + b * L, npairs, I, J, count + b, mean + b * d, M + b * npairs, nb * npairs,
          scratch);
  }
  free(scratch);
  return 0;
}

EXPORT int mc_block_stats(int64_t nb, int64_t L, int64_t d, const double *V, const uint8_t *valid,
                          int64_t npairs, const int64_t *I, const int64_t *J,
                          double *count, double *mean, double *M) {
  return mc_block_stats_flavour(nb, L, d, V, valid, npairs, I, J, count, mean, M, -1);
}

/* One output interval of nb blocks, block by block while its paths are in cache: advance
   nsteps steps (none for the initial time), retire paths that became non-finite (alive
   (nb, L) cleared; their number added to *ndead), evaluate the invariants and reduce the
   block (states then invariants) to count (nb), mean (nb, NX + NU), M (4, nb, npairs). */
#define EXPBITS 0x7ff0000000000000ULL
/* Block b at one output time: retire paths that became non-finite (ok cleared; returns their
   number), evaluate the invariants into U and reduce the block (states then invariants). */
static inline __attribute__((always_inline)) int64_t block_record(int64_t b, int64_t nb, int64_t L, double *X,
                                   const double *p, uint8_t *alive,
                                   int64_t npairs, const int64_t *I, const int64_t *J, double *count,
                                   double *mean, double *M, double *U, double *scratch, const double **rows,
                                   stats_fn stats) {
  const int64_t P = nb * L, d = NX + NU;
  uint8_t *ok = alive + b * L;
  int64_t dead = 0;
  /* any inf/nan in the block: all exponent bits set, i.e. (w & EXPBITS) + 2^52 carries into
     the sign bit (and, add, or: vectorizes on SSE2) */
  uint64_t nonfinite = 0;
  for (int i = 0; i < NX; ++i) {
    const double *xr = X + i * P + b * L;
    for (int64_t l = 0; l < L; ++l) {
      uint64_t w; memcpy(&w, xr + l, sizeof w);
      nonfinite |= (w & EXPBITS) + 0x0010000000000000ULL;
    }
  }
  if (nonfinite >> 63)
    for (int64_t l = 0; l < L; ++l) {
      int fin = 1;
      for (int i = 0; i < NX; ++i) fin &= isfinite(X[i * P + b * L + l]) ? 1 : 0;
      if (ok[l] && !fin) { ok[l] = 0; ++dead; }
    }
  if (NU > 0) invariants_run(P, b * L, L, L, X, p, U);
  for (int64_t v = 0; v < NX; ++v) rows[v] = X + v * P + b * L;
  for (int64_t v = 0; v < NU; ++v) rows[NX + v] = U + v * L;
  stats(L, d, rows, ok, npairs, I, J, count + b, mean + b * d, M + b * npairs, nb * npairs, scratch);
  return dead;
}

#define WORK_ALLOC \
  const int64_t d = NX + NU; \
  const stats_fn stats = pick_stats(); \
  const fill_fn fill = pick_fill(); \
  const size_t nz = (size_t)(NXI > 0 ? NXI : 1) * L, nuv = (size_t)(NU > 0 ? NU : 1) * L; \
  double *z = (double *)malloc(sizeof(double) * (nz + nuv + (d + 1) * L) + sizeof(double *) * d); \
  if (!z) return 1; \
  double *U = z + nz, *scratch = U + nuv; \
  const double **rows = (const double **)(scratch + (d + 1) * L);

/* One output interval of nb blocks, block by block while its paths are in cache: advance
   nsteps steps (none for the initial time), then block_record into count (nb), mean
   (nb, NX + NU), M (4, nb, npairs); the number of newly non-finite paths is added to *ndead. */
EXPORT int mc_interval(int64_t nb, int64_t L, int64_t nsteps, double t0, double h, double *X,
                       uint64_t *states, const double *p, const double *Lf, uint8_t *alive,
                       int64_t npairs, const int64_t *I, const int64_t *J,
                       double *count, double *mean, double *M, int64_t *ndead) {
  WORK_ALLOC
  int64_t dead = 0;
  for (int64_t b = 0; b < nb; ++b) {
    if (nsteps > 0) advance_block(b, nb, L, nsteps, t0, h, X, states, p, Lf, z, fill);
    dead += block_record(b, nb, L, X, p, alive, npairs, I, J, count, mean, M, U, scratch, rows, stats);
  }
  *ndead += dead;
  free(z);
  return 0;
}

/* The whole grid tg (nt) in one call: block by block (a block's paths stay in cache for the
   whole run; blocks are independent, so the numbers equal nt - 1 calls of mc_interval),
   interval k - 1 -> k in steps[k - 1] steps of h = (tg[k] - tg[k - 1]) / steps[k - 1] from
   tg[k - 1].  count (nt, nb), mean (nt, nb, d), M (nt, 4, nb, npairs); dead[k] += the paths
   newly found non-finite at output k. */
#define MC_RUN_ARGS int64_t nb, int64_t L, int64_t nt, const int64_t *steps, const double *tg, double *X, \
                  uint64_t *states, const double *p, const double *Lf, uint8_t *alive, \
                  int64_t npairs, const int64_t *I, const int64_t *J, double *count, double *mean, double *M, \
                  int64_t *dead
#define MC_RUN_BODY \
  WORK_ALLOC \
  for (int64_t b = 0; b < nb; ++b) \
    for (int64_t k = 0; k < nt; ++k) { \
      if (k > 0 && steps[k - 1] > 0) \
        advance_block(b, nb, L, steps[k - 1], tg[k - 1], (tg[k] - tg[k - 1]) / (double)steps[k - 1], X, states, p, \
                      Lf, z, fill); \
      dead[k] += block_record(b, nb, L, X, p, alive, npairs, I, J, count + k * nb, mean + k * nb * d, \
                              M + k * 4 * nb * npairs, U, scratch, rows, stats); \
    } \
  free(z); \
  return 0;
static int mc_run_generic(MC_RUN_ARGS) { MC_RUN_BODY }
/* The same code compiled for AVX2 (4-wide steps and invariants): each path's arithmetic is
   the same IEEE operations in the same order (no FMA, -ffp-contract=off), so the same bits. */
#ifdef MC_AVX2_CLONE
__attribute__((target("avx2"))) static int mc_run_avx2(MC_RUN_ARGS) { MC_RUN_BODY }
#endif
EXPORT int mc_run(MC_RUN_ARGS) {
#ifdef MC_AVX2_CLONE
  if (__builtin_cpu_supports("avx2"))
    return mc_run_avx2(nb, L, nt, steps, tg, X, states, p, Lf, alive, npairs, I, J, count, mean, M, dead);
#endif
  return mc_run_generic(nb, L, nt, steps, tg, X, states, p, Lf, alive, npairs, I, J, count, mean, M, dead);
}
EXPORT int mc_run_portable(MC_RUN_ARGS) {
  return mc_run_generic(nb, L, nt, steps, tg, X, states, p, Lf, alive, npairs, I, J, count, mean, M, dead);
}
"""

#: One block's statistics, instantiated per vector flavour (macros QNAME, Q4, ... above).
_STATS_FN = r"""
static QATTR void QNAME(int64_t L, int64_t d, const double *const *rows, const uint8_t *ok,
                        int64_t npairs, const int64_t *I, const int64_t *J, double *count,
                        double *mean, double *M, int64_t mstride, double *scratch) {
  const int64_t L8 = L - L % SPAN;
  double *dev = scratch;
  int64_t *msk = (int64_t *)(scratch + d * L);
  int64_t ic = 0;  /* integer count: no serial floating-point chain */
  for (int64_t l = 0; l < L; ++l) ic += ok[l] != 0;
  const double cnt = (double)ic;
  const int all = ic == L;  /* every path valid (the usual case): no masks, the same sums */
  if (!all)
    for (int64_t l = 0; l < L; ++l) msk[l] = -(int64_t)(ok[l] != 0);
  double safe = cnt > 0.0 ? cnt : 1.0;
  *count = cnt;
  /* Two accumulators (lanes 0-3 and 4-7): two independent addition chains per sum. */
  for (int64_t v = 0; v < d; ++v) {
    const double *row = rows[v];
    Q4 acc = QZERO, acd = QZERO;
    if (all)
      for (int64_t l = 0; l < L8; l += SPAN) {
        const Q4 x = QLD(row + l), y = QLD(row + l + 4);
        QADD(acc, x); QADD(acd, y);
      }
    else
      for (int64_t l = 0; l < L8; l += SPAN) {
        const Q4 x = QKEEP(QLD(row + l), msk + l), y = QKEEP(QLD(row + l + 4), msk + l + 4);
        QADD(acc, x); QADD(acd, y);
      }
    double s = QTOT(acc) + QTOT(acd);
    for (int64_t l = L8; l < L; ++l) s += ok[l] ? row[l] : 0.0;
    const double mu = s / safe;
    mean[v] = mu;
    if (all) continue;  /* the pair loops subtract the mean as they load: no deviation pass */
    double *dv = dev + v * L;
    for (int64_t l = 0; l < L8; l += 4) QST(dv + l, QKEEP(QSUB1(QLD(row + l), mu), msk + l));
    for (int64_t l = L8; l < L; ++l) dv[l] = ok[l] ? row[l] - mu : 0.0;
  }
  /* Deviations x - mean: computed on load from the rows when every path is valid, else read
     from dev (masked, mean already subtracted; subtracting 0.0 is exact).  The same values
     either way as the deviation pass stored. */
  for (int64_t k = 0; k < npairs; ++k) {
    const double *di = all ? rows[I[k]] : dev + I[k] * L, *dj = all ? rows[J[k]] : dev + J[k] * L;
    const double mi = all ? mean[I[k]] : 0.0, mj = all ? mean[J[k]] : 0.0;
    double s11, s21, s12, s22;
    const Q4 zero = QZERO;
    if (I[k] == J[k]) {
      Q4 a11 = zero, a21 = zero, a22 = zero, b11 = zero, b21 = zero, b22 = zero;
      for (int64_t l = 0; l < L8; l += SPAN) {
        const Q4 x = QSUB1(QLD(di + l), mi), z11 = QMUL(x, x), z21 = QMUL(z11, x), z22 = QMUL(z21, x);
        const Q4 u = QSUB1(QLD(di + l + 4), mi), w11 = QMUL(u, u), w21 = QMUL(w11, u), w22 = QMUL(w21, u);
        QADD(a11, z11); QADD(a21, z21); QADD(a22, z22);
        QADD(b11, w11); QADD(b21, w21); QADD(b22, w22);
      }
      s11 = QTOT(a11) + QTOT(b11); s21 = QTOT(a21) + QTOT(b21); s22 = QTOT(a22) + QTOT(b22);
      for (int64_t l = L8; l < L; ++l) {
        const double x = di[l] - mi, z11 = x * x, z21 = z11 * x;
        s11 += z11; s21 += z21; s22 += z21 * x;
      }
      s12 = s21;
    } else {
      Q4 a11 = zero, a21 = zero, a12 = zero, a22 = zero, b11 = zero, b21 = zero, b12 = zero, b22 = zero;
      for (int64_t l = 0; l < L8; l += SPAN) {
        const Q4 x = QSUB1(QLD(di + l), mi), y = QSUB1(QLD(dj + l), mj), z11 = QMUL(x, y), z21 = QMUL(z11, x);
        const Q4 z12 = QMUL(z11, y), z22 = QMUL(z21, y);
        const Q4 u = QSUB1(QLD(di + l + 4), mi), w = QSUB1(QLD(dj + l + 4), mj), w11 = QMUL(u, w);
        const Q4 w21 = QMUL(w11, u);
        const Q4 w12 = QMUL(w11, w), w22 = QMUL(w21, w);
        QADD(a11, z11); QADD(a21, z21); QADD(a12, z12); QADD(a22, z22);
        QADD(b11, w11); QADD(b21, w21); QADD(b12, w12); QADD(b22, w22);
      }
      s11 = QTOT(a11) + QTOT(b11); s21 = QTOT(a21) + QTOT(b21);
      s12 = QTOT(a12) + QTOT(b12); s22 = QTOT(a22) + QTOT(b22);
      for (int64_t l = L8; l < L; ++l) {
        const double x = di[l] - mi, y = dj[l] - mj, z11 = x * y, z21 = z11 * x;
        s11 += z11; s21 += z21; s12 += z11 * y; s22 += z21 * y;
      }
    }
    M[0 * mstride + k] = s11;
    M[1 * mstride + k] = s21;
    M[2 * mstride + k] = s12;
    M[3 * mstride + k] = s22;
  }
}
"""


def _c_double(v: float) -> str:
    v = float(v)
    if np.isnan(v):
        return "(0.0/0.0)"
    if np.isinf(v):
        return "(1.0/0.0)" if v > 0 else "(-1.0/0.0)"
    return v.hex()


# C spelling of each SX operation (CasADi's semantics: comparisons give 0/1).
_C_OPS = {
    ca.OP_ASSIGN: "{a}", ca.OP_ADD: "({a} + {b})", ca.OP_SUB: "({a} - {b})", ca.OP_MUL: "({a} * {b})",
    ca.OP_DIV: "({a} / {b})", ca.OP_NEG: "(-{a})", ca.OP_EXP: "exp({a})", ca.OP_LOG: "log({a})",
    ca.OP_POW: "pow({a}, {b})", ca.OP_CONSTPOW: "pow({a}, {b})", ca.OP_SQRT: "sqrt({a})",
    ca.OP_SQ: "({a} * {a})", ca.OP_TWICE: "({a} + {a})", ca.OP_SIN: "sin({a})", ca.OP_COS: "cos({a})",
    ca.OP_TAN: "tan({a})", ca.OP_ASIN: "asin({a})", ca.OP_ACOS: "acos({a})", ca.OP_ATAN: "atan({a})",
    ca.OP_LT: "(double)({a} < {b})", ca.OP_LE: "(double)({a} <= {b})", ca.OP_EQ: "(double)({a} == {b})",
    ca.OP_NE: "(double)({a} != {b})", ca.OP_NOT: "(double)(!{a})", ca.OP_AND: "(double)({a} && {b})",
    ca.OP_OR: "(double)({a} || {b})", ca.OP_FLOOR: "floor({a})", ca.OP_CEIL: "ceil({a})",
    ca.OP_FMOD: "fmod({a}, {b})", ca.OP_REMAINDER: "remainder({a}, {b})", ca.OP_FABS: "fabs({a})",
    ca.OP_SIGN: "({a} < 0 ? -1.0 : ({a} > 0 ? 1.0 : {a}))", ca.OP_COPYSIGN: "copysign({a}, {b})",
    ca.OP_IF_ELSE_ZERO: "({a} != 0 ? {b} : 0.0)", ca.OP_ERF: "erf({a})", ca.OP_FMIN: "fmin({a}, {b})",
    ca.OP_FMAX: "fmax({a}, {b})", ca.OP_INV: "(1.0 / {a})", ca.OP_SINH: "sinh({a})", ca.OP_COSH: "cosh({a})",
    ca.OP_TANH: "tanh({a})", ca.OP_ASINH: "asinh({a})", ca.OP_ACOSH: "acosh({a})", ca.OP_ATANH: "atanh({a})",
    ca.OP_ATAN2: "atan2({a}, {b})", ca.OP_LOG1P: "log1p({a})", ca.OP_EXPM1: "expm1({a})",
    ca.OP_HYPOT: "hypot({a}, {b})", ca.OP_LOGSUMEXP: "(fmax({a}, {b}) + log1p(exp(-fabs({a} - {b}))))",
}


def emit_c(name: str, inputs, outputs, read, write, per_path) -> tuple[list[str], list[str]]:
    """C statements evaluating ``outputs(inputs)`` (SX): ``(prelude, body)``.

    ``read[i](k)`` is the C expression of element ``k`` of input ``i``; ``write[i](k, v)``
    the statement storing value ``v`` as element ``k`` of output ``i``; inputs with
    ``per_path[i]`` vary per path.  Every instruction whose operands do not vary per
    path (parameters, time, step size: e.g. ``1/J`` or ``sqrt(h)``) goes to the
    prelude, evaluated once per step instead of once per path, and a per-path value divided
    by a path-independent one becomes a multiply by its reciprocal (taken in the prelude).  Values are named per
    instruction (SSA), so the compiler allocates registers freely.
    """
    fun = sx_function(name, inputs, outputs, cse=True)
    work: dict[int, tuple[str, bool]] = {}
    pre, reads, body, stores = [], [], [], []
    for ins in instructions(fun):
        k = ins.k
        if ins.kind == "input":
            varies = bool(per_path[ins.where[0]])
            nm = f"v{k}" if varies else f"s{k}"
            (reads if varies else pre).append(f"const double {nm} = {read[ins.where[0]](ins.where[1])};")
            work[ins.slot] = (nm, varies)
        elif ins.kind == "output":
            stores.append(write[ins.where[0]](ins.where[1], work[ins.args[0]][0]))
        elif ins.kind == "const":
            work[ins.slot] = (_c_double(ins.value), False)
        elif ins.op == ca.OP_DIV and work[ins.args[0]][1] and not work[ins.args[1]][1]:
            # a per-path value over a path-independent one (x / J): the reciprocal once per
            # step in the prelude, a multiply per path (a division per path cost more than the
            # rest of the EM step; x * (1/J) differs from x / J by at most an ulp)
            pre.append(f"const double r{k} = 1.0 / {work[ins.args[1]][0]};")
            body.append(f"const double v{k} = ({work[ins.args[0]][0]} * r{k});")
            work[ins.slot] = (f"v{k}", True)
        elif ins.op in _C_OPS:
            args = [work[i] for i in ins.args]
            varies = any(a[1] for a in args)
            nm = f"v{k}" if varies else f"s{k}"
            expr = _C_OPS[ins.op].format(a=args[0][0], b=args[1][0] if len(args) > 1 else "")
            (body if varies else pre).append(f"const double {nm} = {expr};")
            work[ins.slot] = (nm, varies)
        else:
            raise UnsupportedOperation(
                f"the C kernel has no translation of the CasADi operation {op_name(ins.op)} "
                f"in {name!r}; use backend='numpy'"
            )
    return pre, reads + body + stores


def _source(se, sde) -> str:
    """The whole C source: RNG, the generated step and invariant loops, statistics."""
    n, draws, nu = sde.n, se.xi.numel(), len(sde.invariants)
    x_next = ca.substitute(se.x_next, ca.vec(se.L1), ca.vec(se.L0))
    m = se.L0.shape[0]
    if m > 1 and sde.noise_cov.sparsity().is_diag():
        # A structurally diagonal Q has the diagonal factor sqrt(diag Q) (engines.factor),
        # so only L's diagonal enters: m products per path instead of a dense m x m product.
        off = [se.L0[i, j] for j in range(m) for i in range(m) if i != j]
        x_next = ca.substitute(x_next, ca.vertcat(*off), ca.SX.zeros(len(off)))
    p_sym = sde.param_vector
    Lrow = ca.vec(se.L0.T)  # row-major, as numpy passes it
    step_pre, step_body = emit_c(
        "step", [se.t, se.h, se.x, se.xi, p_sym, Lrow], [x_next],
        read=[lambda k: "t", lambda k: "h", lambda k: f"X[{k} * P + o]", lambda k: f"z[{k} * L + l]",
              lambda k: f"p[{k}]", lambda k: f"Lf[{k}]"],
        write=[lambda k, v: f"X[{k} * P + o] = {v};"],
        per_path=[False, False, True, True, False, False],
    )
    inv_pre, inv_body = [], []
    if nu:
        inv_pre, inv_body = emit_c(
            "invariants", [sde.state, p_sym], [ca.vertcat(*sde.invariants.values())],
            read=[lambda k: f"X[{k} * P + o]", lambda k: f"p[{k}]"],
            write=[lambda k, v: f"U[{k} * LU + l] = {v};"],
            per_path=[True, False],
        )
    T = ziggurat_tables()
    ind = "\n        "
    return _DRIVER % {
        "k": ", ".join(f"{v}ULL" for v in T.k),
        "w": ", ".join(_c_double(v) for v in T.w),
        "f": ", ".join(_c_double(v) for v in T.f),
        "r": _c_double(T.r),
        "nx": n, "nxi": draws, "nu": nu,
        "stats_fn": _STATS_FN,
        "step_pre": ind.join(step_pre), "step_body": ("\n          ").join(step_body),
        "inv_pre": ind.join(inv_pre), "inv_body": ("\n      ").join(inv_body),
    }


def _compile(source: str) -> Path:
    """The kernel as a cached shared library (one compile helper for the whole package:
    [`shared_library`][casmom.codegen.compiler.shared_library], which also chooses the private cache
    directory and its fallback, and checks the library's recorded hash)."""
    try:
        return shared_library(source, stem="mc", flags=_FLAGS)
    except (CompilerNotFoundError, CompileError) as exc:
        raise CompilerUnavailable(f"the Monte Carlo kernel cannot be compiled: {exc}; or use backend='numpy'") from exc


_DP = np.ctypeslib.ndpointer(dtype=np.float64, flags="C_CONTIGUOUS")
_UP = np.ctypeslib.ndpointer(dtype=np.uint64, flags="C_CONTIGUOUS")
_BP = np.ctypeslib.ndpointer(dtype=np.uint8, flags="C_CONTIGUOUS")
_IP = np.ctypeslib.ndpointer(dtype=np.int64, flags="C_CONTIGUOUS")
_I64, _F64, _VP = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p


@dataclass(frozen=True)
class CKernel:
    """Compiled kernel of one (model structure, scheme).  ``p`` (flat parameters) and
    ``L`` (row-major noise factor) are the runtime inputs.

    Picklable: a kernel travels as its C ``source`` (and the runtime inputs) and is loaded
    again on the other side from the compile cache, compiling it there if that machine has
    not yet (a Dask worker: [`cluster`][casmom.montecarlo.cluster]); the library handle never
    leaves its process."""

    n: int
    draws: int
    nu: int
    p: np.ndarray
    L: np.ndarray
    path: Path
    lib: ctypes.CDLL
    source: str

    @classmethod
    def build(cls, sde, step_expr, values, Lnum: np.ndarray) -> CKernel:
        p = np.ascontiguousarray(sde.flat_params(values), dtype=float)
        if p.size == 0:
            p = np.zeros(1)
        return _load_kernel(sde.n, step_expr.xi.numel(), len(sde.invariants), p,
                            np.ascontiguousarray(Lnum, float).ravel(), _source(step_expr, sde))

    def __reduce__(self):
        return _load_kernel, (self.n, self.draws, self.nu, self.p, self.L, self.source)

    @staticmethod
    def _ok(code: int, what: str) -> None:
        if code != 0:
            raise MemoryError(f"the C Monte Carlo kernel could not allocate its work buffer in {what}")

    def raw(self, state: np.ndarray, count: int) -> np.ndarray:
        """``count`` raw xoshiro256++ outputs of one request to the block generator ``state``
        ([`STATE_WORDS`][casmom.montecarlo.rng.STATE_WORDS] uint64, advanced in place)."""
        _state_words(state)
        out = np.empty(count, dtype=np.uint64)
        self.lib.mc_raw(state, count, out)
        return out

    #: Code paths of the normal generator: portable x86-64 / any CPU, AVX2, AVX-512.
    FLAVOURS = ("portable", "avx2", "avx512")

    def normals(self, state: np.ndarray, count: int, out: np.ndarray | None = None, *,
                flavour: str | None = None) -> np.ndarray | None:
        """``count`` ziggurat normals of one request to ``state`` (advanced in place), into
        ``out`` if given.  ``flavour`` forces one code path of `FLAVOURS` (for tests;
        None when this CPU has not got it); default: the fastest this CPU has."""
        _state_words(state)
        out = np.empty(count) if out is None else out[:count]
        if flavour is None:
            self.lib.mc_normals(state, count, out)
            return out
        return None if self.lib.mc_normals_flavour(state, count, out, self.FLAVOURS.index(flavour)) else out

    def step_eval(self, X: np.ndarray, xi: np.ndarray, t: float, h: float) -> np.ndarray:
        """One step from ``X (n, P)`` with the draws ``xi (n_draws, P)`` (for tests)."""
        X = np.array(X, dtype=float, order="C")
        self.lib.mc_step_eval(X.shape[1], t, h, X, np.ascontiguousarray(xi, float), self.p, self.L)
        return X

    def init(self, X: np.ndarray, states: np.ndarray, mean0: np.ndarray, C0: np.ndarray) -> None:
        _, nb, L = X.shape
        self._ok(self.lib.mc_init(nb, L, X, states, np.ascontiguousarray(mean0, float),
                                  np.ascontiguousarray(C0, float)), "mc_init")

    def advance(self, X: np.ndarray, states: np.ndarray, nsteps: int, t0: float, h: float) -> None:
        _, nb, L = X.shape
        _contiguous(X, states)
        code = self.lib.mc_advance(nb, L, nsteps, t0, h, X.ctypes.data, states.ctypes.data,
                                   self.p.ctypes.data, self.L.ctypes.data)
        self._ok(code, "mc_advance")

    def invariants(self, V: np.ndarray, X: np.ndarray) -> None:
        """Write ``U(x)`` into ``V[n:]`` (``V (d, nb, L)`` and ``X (n, nb, L)`` C-contiguous)."""
        if self.nu:
            _contiguous(V, X)
            P = X.shape[1] * X.shape[2]
            U = V.ctypes.data + 8 * self.n * P  # rows n.. of V
            self.lib.mc_invariants(P, X.ctypes.data, self.p.ctypes.data, U)

    def block_moments_into(self, V, valid, pairs, count, mean, M, *, flavour: str | None = None) -> bool:
        """Per-block moments of ``V (d, nb, L)`` over ``valid (nb, L)`` into ``count (nb,)``,
        ``mean (nb, d)``, ``M (4, nb, npairs)`` (all C-contiguous).  ``flavour`` ``'sse2'`` or
        ``'avx'`` forces one code path (for tests; returns False when this CPU lacks it)."""
        d, nb, L = V.shape
        _contiguous(V, valid, count, mean, M, pairs.I, pairs.J)
        if pairs.I.dtype != np.int64 or valid.dtype != np.bool_:
            raise TypeError("block_moments_into: pair indices must be int64 and valid a bool array")
        which = {None: -1, "sse2": 0, "avx": 1}[flavour]
        code = self.lib.mc_block_stats_flavour(nb, L, d, V.ctypes.data, valid.ctypes.data, pairs.I.size,
                                               pairs.I.ctypes.data, pairs.J.ctypes.data,
                                               count.ctypes.data, mean.ctypes.data, M.ctypes.data, which)
        if code == 2:
            return False
        self._ok(code, "mc_block_stats")
        return True

    def run_grid(self, X, states, alive, pairs, t, steps, count, mean, M, *, portable: bool = False) -> np.ndarray:
        """The whole output grid ``t (nt,)`` (``steps (nt-1,)`` per interval) in one kernel call,
        block by block: the numbers of ``nt - 1`` `recorder` calls.  Fills ``count (nt, nb)``,
        ``mean (nt, nb, d)``, ``M (nt, 4, nb, npairs)``; returns the paths newly found
        non-finite at each output time ``(nt,)``.  ``portable`` forces the baseline x86-64
        code (no AVX2 clone; the same numbers, for tests)."""
        _, nb, L = X.shape
        t = np.ascontiguousarray(t, dtype=float)
        steps = np.ascontiguousarray(steps, dtype=np.int64)
        nt = t.size
        _contiguous(X, states, alive, count, mean, M, pairs.I, pairs.J)
        d = self.n + self.nu
        shapes = (alive.shape, alive.dtype, count.shape, mean.shape, M.shape, steps.shape)
        if shapes != ((nb, L), np.bool_, (nt, nb), (nt, nb, d), (nt, 4, nb, pairs.I.size), (nt - 1,)):
            raise ValueError("internal error: run_grid arrays do not match the paths")
        dead = np.zeros(nt, dtype=np.int64)
        fn = self.lib.mc_run_portable if portable else self.lib.mc_run
        code = fn(nb, L, nt, steps.ctypes.data, t.ctypes.data, X.ctypes.data, states.ctypes.data,
                  self.p.ctypes.data, self.L.ctypes.data, alive.ctypes.data, pairs.I.size,
                  pairs.I.ctypes.data, pairs.J.ctypes.data, count.ctypes.data, mean.ctypes.data,
                  M.ctypes.data, dead.ctypes.data)
        self._ok(code, "mc_run")
        return dead

    def recorder(self, X, states, alive, pairs, count, mean, M):
        """A function ``run(k, nsteps, t0, h) -> retired`` that advances ``X (n, nb, L)`` by
        ``nsteps`` steps (0: none), clears ``alive (nb, L)`` for paths that became non-finite
        and reduces each block (states, then invariants) into ``count[k] (nb,)``,
        ``mean[k] (nb, d)``, ``M[k] (4, nb, npairs)``: one kernel call per output time,
        block by block while the block is in cache.  ``retired`` is the number of paths
        newly found non-finite.  The arrays are checked once and passed by address (they
        must stay alive and in place while ``run`` is used)."""
        _, nb, L = X.shape
        _contiguous(X, states, alive, count, mean, M, pairs.I, pairs.J)
        if pairs.I.dtype != np.int64 or pairs.J.dtype != np.int64 or alive.dtype != np.bool_:
            raise TypeError("recorder: pair indices must be int64 and alive a bool array")
        d = self.n + self.nu
        shapes = (alive.shape, count.shape[1:], mean.shape[1:], M.shape[1:])
        if shapes != ((nb, L), (nb,), (nb, d), (4, nb, pairs.I.size)):
            raise ValueError("internal error: recorder arrays do not match the paths")
        dead = np.zeros(1, dtype=np.int64)
        fn, npairs = self.lib.mc_interval, pairs.I.size
        fixed = (X.ctypes.data, states.ctypes.data, self.p.ctypes.data, self.L.ctypes.data, alive.ctypes.data)
        ij = (pairs.I.ctypes.data, pairs.J.ctypes.data)
        cb, cs = count.ctypes.data, count.strides[0]
        mb, ms = mean.ctypes.data, mean.strides[0]
        Mb, Ms = M.ctypes.data, M.strides[0]
        db = dead.ctypes.data
        nt = count.shape[0]

        def run(k: int, nsteps: int, t0: float, h: float) -> int:
            if not 0 <= k < nt:
                raise IndexError(f"internal error: output index {k} outside 0..{nt - 1}")
            dead[0] = 0
            self._ok(fn(nb, L, nsteps, t0, h, *fixed, npairs, *ij, cb + k * cs, mb + k * ms, Mb + k * Ms, db),
                     "mc_interval")
            return int(dead[0])

        run.owners = (X, states, alive, count, mean, M, pairs, dead)  # keep the addresses valid
        return run


def _load_kernel(n: int, draws: int, nu: int, p: np.ndarray, L: np.ndarray, source: str) -> CKernel:
    """The kernel of C ``source``: compiled (or found in the cache), loaded and bound."""
    path = _compile(source)
    lib = ctypes.CDLL(str(path))
    lib.mc_raw.argtypes = [_UP, _I64, _UP]
    lib.mc_raw.restype = None
    lib.mc_normals.argtypes = [_UP, _I64, _DP]
    lib.mc_normals.restype = None
    lib.mc_normals_flavour.argtypes = [_UP, _I64, _DP, _I64]
    lib.mc_normals_flavour.restype = ctypes.c_int
    lib.mc_init.argtypes = [_I64, _I64, _DP, _UP, _DP, _DP]
    lib.mc_step_eval.argtypes = [_I64, _F64, _F64, _DP, _DP, _DP, _DP]
    lib.mc_step_eval.restype = None
    # The per-interval calls take raw addresses: ndpointer's checks cost more than the call.
    lib.mc_advance.argtypes = [_I64, _I64, _I64, _F64, _F64, _VP, _VP, _VP, _VP]
    lib.mc_invariants.argtypes = [_I64, _VP, _VP, _VP]
    lib.mc_block_stats.argtypes = [_I64, _I64, _I64, _VP, _VP, _I64, _VP, _VP, _VP, _VP, _VP]
    lib.mc_block_stats_flavour.argtypes = [_I64, _I64, _I64, _VP, _VP, _I64, _VP, _VP, _VP, _VP, _VP, _I64]
    lib.mc_block_stats_flavour.restype = ctypes.c_int
    lib.mc_interval.argtypes = [_I64, _I64, _I64, _F64, _F64, _VP, _VP, _VP, _VP, _VP, _I64, _VP, _VP,
                                _VP, _VP, _VP, _VP]
    for fn in (lib.mc_run, lib.mc_run_portable):
        fn.argtypes = [_I64, _I64, _I64, _VP, _VP, _VP, _VP, _VP, _VP, _VP, _I64, _VP, _VP, _VP, _VP, _VP, _VP]
    for fn in (lib.mc_init, lib.mc_advance, lib.mc_invariants, lib.mc_block_stats, lib.mc_interval, lib.mc_run,
               lib.mc_run_portable):
        fn.restype = ctypes.c_int
    return CKernel(n, draws, nu, p, L, path, lib, source)


def _state_words(state: np.ndarray) -> None:
    if state.dtype != np.uint64 or state.shape != (STATE_WORDS,) or not state.flags.c_contiguous:
        raise ValueError(f"internal error: a block generator state is {STATE_WORDS} contiguous uint64 words")


def _contiguous(*arrays) -> None:
    # Raw addresses are only safe on C-contiguous buffers; a view here is a bug, not user error.
    for a in arrays:
        if not a.flags.c_contiguous:
            raise ValueError("internal error: the C Monte Carlo kernel needs C-contiguous arrays")
