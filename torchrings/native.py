"""The step's hot loops in hand-written C: the pair loop and the rest of the step (x86
AVX2, float32, CPU), the step table's build (x86 AVX2, float32 and float64, CPU) and the
noise's normal draws.

**The pair loop.** The compiled step's pair loop (:func:`torchrings.kernels.pair_block`)
gathers two coordinates per slot of the step table. Inductor's C++ code gathers lane by
lane through a stack buffer; the AVX2 ``vgatherdps`` instruction does it in one. On the
development host (AMD EPYC, AVX2, 1 thread) the main table's loop takes 2.0 ms where
inductor's takes 4.1 ms for 9 x 10^5 slots, and the results are equal bit for bit: the
same IEEE operations lane by lane, in the same order, no contraction to FMA.
:func:`step_pair_sums` (the whole table: main part, overflow levels and their add-back,
in one call) and :func:`pair_sums` (one table) are ``torch.library`` custom ops, so that
the compiled step calls them from its graph as extern kernels and fuses the rest around
them; the eager step calls them directly. They are used where :func:`active` holds:
float32 tensors on the CPU, a CPU with AVX2, the kernel built and checked.

**The rest of the step.** :func:`ring_step` computes, from the pair sums,
:func:`torchrings.kernels.ring_forces` (the wall, the contact-averaged tension, the
perimeter and area terms) and :func:`torchrings.integrate.euler_update` (the move and
each replica's largest displacement), operation by operation as inductor compiles them,
8 particles a vector in flat order. :func:`step_fused` is the whole step but the
polarity in one call and one pass: the padded planes, the levels' sums, then for 8
particles at a time their main-table sums, the levels' add-back, their forces and move,
so that the sums never go to memory. Where :func:`ring_active` holds (:func:`active` and
the ring code it mirrors unchanged), :func:`torchrings.integrate.fused_step` calls it,
eagerly even in a compiled simulation (nothing is left to compile), and the trajectory
is the compiled torch step's bit for bit. An edit to ``ring_forces`` (a new bonded
term) turns only this off.

**The noise.** :func:`normals` gives ``torch.randn``'s float64 normals bit for bit from
its uniforms, the Box-Muller transform of ATen's ``normal_fill`` over the threads.

**The table build.** :func:`table_count` and :func:`table_fill` are the count and fill
passes of :func:`torchrings.step_table.compiled_step_pairs` (the keep bits of each
particle's stencil runs, then its neighbours in run order), one C loop over the
particles each (the float32 count pass vectorised over the candidates of each stencil
run, which lie contiguous in the sorted order: plain loads, no gathers), in
place of the compiled count pass, the ``K0`` row pops and the overflow fills. Integer
results: the same table bit for bit. Used where :func:`build_active` holds (the CPU,
float32 or float64), by the compiled step and also by the eager one, which then builds
its table the same way and searches the Verlet list itself only on demand.

**The records.** :func:`ring_contacts` (the ring-neighbour table of the observables,
from a cell grid) and :func:`ring_components` (its type-1 clusters, by union-find)
replace the torch search and the vectorised hooking of
:mod:`torchrings.observables` on the CPU, where :func:`records_active` holds (integer
results: the same table and labels).

Figures: ``benchmarks/RESULTS.md``, issue 19, ninth, tenth and fifteenth sessions.

:func:`load` builds the C once (with the C compiler, ``$CC`` or ``cc``, about a second)
into the cache folder ``$TORCHRINGS_CACHE_DIR`` (default ``~/.cache/torchrings``), keyed
by a hash of the source and flags, and checks it: the code it mirrors must be unchanged
(:data:`MIRRORED`), and the pair loop must agree with ``pair_block`` on a test table.
``TORCHRINGS_NATIVE=0`` turns all of it off (the step then runs inductor's or eager
torch's code: the same trajectories bit for bit when compiled, the same forces to
rounding when eager); so does :func:`disabled` (tests, A/B benchmarks).
"""

from __future__ import annotations

import ast
import collections
import ctypes
import hashlib
import inspect
import io
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import tokenize
import weakref
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

log = logging.getLogger("torchrings")

#: The kernel. ``pair_sums`` fills ``out`` (4, Q): ``sum coef (x_k - x_i)``, the same in
#: y, the type-1 and the all-other-ring contact counts of each column, exactly as
#: :func:`torchrings.kernels.pair_block` computes them (per lane: the same operations in
#: the same order as inductor's AVX2 code, including its NaN-propagating ``maximum`` and
#: ``rsqrt = 1 / sqrt``), with ``rows`` (or the column itself when NULL) the particle
#: whose own coordinates a column uses.
SOURCE = r"""
#include <immintrin.h>
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>

static inline float scalar_max(float a, float b) {
  return (a != a || b != b) ? NAN : (a > b ? a : b);
}

/* inductor's maximum of 8 lanes: NaN where either is NaN */
static inline __m256 max_nan(__m256 a, __m256 b) {
  return _mm256_or_ps(_mm256_max_ps(a, b), _mm256_cmp_ps(a, b, _CMP_UNORD_Q));
}

typedef struct { __m256 fx, fy, n1, na; } pair_lanes;

/* The sums of 8 columns c .. c + 7 of one table (K slots a column, Q columns a row) whose
   own coordinates are px, py. full: all 8 columns exist, else only the lanes of valid
   (a last, partial vector: the others read slot 0 and are not used). */
static inline __attribute__((always_inline)) pair_lanes pair_vec(
    const float* xs, const float* ys, const int32_t* pk, int64_t K, int64_t Q, int64_t c,
    __m256 px, __m256 py, __m256i valid, int full, float eps_c, float eps_adh, float inv_s,
    float s2, float la2, float lL2) {
  const __m256i mask = _mm256_set1_epi32(536870911);
  const __m256 vs2 = _mm256_set1_ps(s2), vla2 = _mm256_set1_ps(la2);
  const __m256 vlL2 = _mm256_set1_ps(lL2), veps_c = _mm256_set1_ps(eps_c);
  const __m256 veps_adh = _mm256_set1_ps(eps_adh), vinv = _mm256_set1_ps(inv_s);
  const __m256 tiny = _mm256_set1_ps(1e-30f), one = _mm256_set1_ps(1.0f);
  const __m256i izero = _mm256_setzero_si256(), itwo = _mm256_set1_epi32(2);
  __m256 a0 = _mm256_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
  for (int64_t k = 0; k < K; ++k) {
    __m256i p = full ? _mm256_loadu_si256((const __m256i*)(pk + k * Q + c))
                     : _mm256_maskload_epi32(pk + k * Q + c, valid);
    __m256i idx = _mm256_and_si256(p, mask);
    __m256i code = _mm256_srai_epi32(p, 29);
    __m256 gx = _mm256_sub_ps(_mm256_i32gather_ps(xs, idx, 4), px);
    __m256 gy = _mm256_sub_ps(_mm256_i32gather_ps(ys, idx, 4), py);
    __m256 r2 = _mm256_add_ps(_mm256_mul_ps(gx, gx), _mm256_mul_ps(gy, gy));
    __m256 other = _mm256_castsi256_ps(_mm256_cmpgt_epi32(code, izero));
    __m256 adh = _mm256_and_ps(other, _mm256_cmp_ps(r2, vla2, _CMP_LE_OQ));
    __m256 w = _mm256_mul_ps(_mm256_and_ps(adh, one), veps_adh);
    w = _mm256_blendv_ps(w, veps_c, _mm256_cmp_ps(r2, vs2, _CMP_LE_OQ));
    __m256 rs = _mm256_div_ps(one, _mm256_sqrt_ps(max_nan(r2, tiny)));
    __m256 coef = _mm256_mul_ps(w, _mm256_sub_ps(rs, vinv));
    a0 = _mm256_add_ps(a0, _mm256_mul_ps(coef, gx));
    a1 = _mm256_add_ps(a1, _mm256_mul_ps(coef, gy));
    __m256 cont = _mm256_and_ps(_mm256_and_ps(other, _mm256_cmp_ps(r2, vlL2, _CMP_LE_OQ)), one);
    a2 = _mm256_add_ps(a2, cont);
    __m256 t1 = _mm256_castsi256_ps(_mm256_cmpeq_epi32(code, itwo));
    a3 = _mm256_add_ps(a3, _mm256_and_ps(t1, cont));
  }
  pair_lanes out = {a0, a1, a3, a2};
  return out;
}

void pair_sums(const float* xs, const float* ys, const int32_t* pk, const int64_t* rows,
               int64_t K, int64_t Q, float eps_c, float eps_adh, float inv_s, float s2,
               float la2, float lL2, int64_t threads, float* out) {
  float* fx = out;
  float* fy = out + Q;
  float* n1 = out + 2 * Q;
  float* na = out + 3 * Q;
  const int64_t nvec = Q / 8;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t v = 0; v < nvec; ++v) {
    const int64_t c = 8 * v;
    __m256 px, py;
    if (rows) {
      __m256i r = _mm256_setr_epi32((int)rows[c], (int)rows[c + 1], (int)rows[c + 2],
                                    (int)rows[c + 3], (int)rows[c + 4], (int)rows[c + 5],
                                    (int)rows[c + 6], (int)rows[c + 7]);
      px = _mm256_i32gather_ps(xs, r, 4);
      py = _mm256_i32gather_ps(ys, r, 4);
    } else {
      px = _mm256_loadu_ps(xs + c);
      py = _mm256_loadu_ps(ys + c);
    }
    const pair_lanes a = pair_vec(xs, ys, pk, K, Q, c, px, py, _mm256_set1_epi32(-1), 1,
                                  eps_c, eps_adh, inv_s, s2, la2, lL2);
    _mm256_storeu_ps(fx + c, a.fx);
    _mm256_storeu_ps(fy + c, a.fy);
    _mm256_storeu_ps(n1 + c, a.n1);
    _mm256_storeu_ps(na + c, a.na);
  }
  for (int64_t c = 8 * nvec; c < Q; ++c) { /* the last columns, lane by lane */
    const int64_t own = rows ? rows[c] : c;
    const float px = xs[own], py = ys[own];
    float a0 = 0.0f, a1 = 0.0f, a2 = 0.0f, a3 = 0.0f;
    for (int64_t k = 0; k < K; ++k) {
      const int32_t p = pk[k * Q + c];
      const int32_t idx = p & 536870911, code = p >> 29;
      const float gx = xs[idx] - px, gy = ys[idx] - py;
      const float r2 = gx * gx + gy * gy;
      const int other = code > 0;
      const float w = r2 <= s2 ? eps_c : (float)(other && r2 <= la2) * eps_adh;
      const float coef = w * (1.0f / sqrtf(scalar_max(r2, 1e-30f)) - inv_s);
      a0 = a0 + coef * gx;
      a1 = a1 + coef * gy;
      const float cont = (float)(other && r2 <= lL2);
      a2 = a2 + cont;
      a3 = a3 + (code == 2 ? cont : 0.0f);
    }
    fx[c] = a0;
    fy[c] = a1;
    n1[c] = a3;
    na[c] = a2;
  }
}

/* The whole table: the main part's sums (column c = particle c), then each overflow
   level's, added back through its slot as kernels.step_force_planes adds them (level by
   level, +0.0 for a particle without a column). scratch holds 4 Q floats of the widest
   level. */
void step_pair_sums(const float* xs, const float* ys, const int32_t* main_pk, int64_t K0,
                    int64_t P, int64_t levels, const int32_t* const* level_pk,
                    const int64_t* level_K, const int64_t* level_Q,
                    const int64_t* const* level_rows, const int64_t* const* level_slot,
                    float eps_c, float eps_adh, float inv_s, float s2, float la2, float lL2,
                    int64_t threads, float* out, float* scratch) {
  pair_sums(xs, ys, main_pk, 0, K0, P, eps_c, eps_adh, inv_s, s2, la2, lL2, threads, out);
  for (int64_t l = 0; l < levels; ++l) {
    const int64_t Q = level_Q[l];
    const int64_t* slot = level_slot[l];
    pair_sums(xs, ys, level_pk[l], level_rows[l], level_K[l], Q, eps_c, eps_adh, inv_s, s2,
              la2, lL2, threads, scratch);
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
    for (int64_t i = 0; i < P; ++i) {
      const int64_t c = slot[i];
      for (int q = 0; q < 4; ++q) {
        out[q * P + i] = out[q * P + i] + (c < Q ? scratch[q * Q + c] : 0.0f);
      }
    }
  }
}

/* The step table's build (torchrings.step_table.compiled_step_pairs), in two passes over
   the cell-sorted particles p: table_count keeps the candidates of each stencil run as
   the bits of one word (words[r * P + p]) and counts each particle's neighbours
   (counts[i], original index i); table_fill writes each particle's kept candidates in run
   order into the main table (slots 0 .. K0 - 1, column i) and into its column of each
   overflow level. The keep rule is step_table._candidates' and the slots are
   _pop_lowest's and _fill_pass's, bit for bit. REAL is float or double. */
#define TABLE_KERNELS(SUFFIX, REAL)                                                     \
static inline void count_one_##SUFFIX(const REAL* sx, const REAL* sy,                   \
                                      const int32_t* tagged, const int32_t* first,      \
                                      const int32_t* start, const int32_t* length,      \
                                      int64_t P, int64_t n, REAL cut2, REAL inner,      \
                                      int64_t p, int64_t* words, int64_t* counts) {     \
  const int32_t i = tagged[p] & 1073741823, f = first[p];                               \
  const REAL x = sx[p], y = sy[p];                                                      \
  int64_t total = 0;                                                                    \
  for (int r = 0; r < 5; ++r) {                                                         \
    const int32_t s = start[r * P + p], len = length[r * P + p];                        \
    int64_t w = 0;                                                                      \
    for (int32_t b = 0; b < len; ++b) {                                                 \
      const int32_t c = s + b;                                                          \
      const REAL dx = sx[c] - x, dy = sy[c] - y;                                        \
      const REAL r2 = dx * dx + dy * dy;                                                \
      const int32_t j = tagged[c] & 1073741823;                                         \
      const int same = j >= f && j < f + n;                                             \
      const int32_t gap = j > i ? j - i : i - j;                                        \
      const int bonded = gap == 1 || gap == n - 1;                                      \
      const REAL limit = same ? ((c == p || bonded) ? (REAL)-1.0 : inner) : cut2;       \
      if (r2 <= limit) w |= (int64_t)1 << b;                                            \
    }                                                                                   \
    words[r * P + p] = w;                                                               \
    total += __builtin_popcountll((unsigned long long)w);                               \
  }                                                                                     \
  counts[i] = total;                                                                    \
}                                                                                       \
void table_count_##SUFFIX(const REAL* sx, const REAL* sy, const int32_t* tagged,        \
                          const int32_t* first, const int32_t* start,                   \
                          const int32_t* length, int64_t P, int64_t n, REAL cut2,       \
                          REAL same2, int64_t threads, int64_t* words, int64_t* counts) { \
  const REAL inner = same2 < cut2 ? same2 : cut2;                                       \
  _Pragma("omp parallel for if (threads > 1) num_threads(threads) schedule(static)")    \
  for (int64_t p = 0; p < P; ++p) {                                                     \
    count_one_##SUFFIX(sx, sy, tagged, first, start, length, P, n, cut2, inner, p,      \
                       words, counts);                                                  \
  }                                                                                     \
}
TABLE_KERNELS(f32, float)
TABLE_KERNELS(f64, double)

/* The keep rule of count_one_f32 for 8 candidates at once (both vector count passes):
   candidate c (sorted position) with index j, squared distance r2, of the particle at
   sorted position p with index i whose ring's particles are f .. fn - 1; valid: lanes in
   the run. A candidate of the same ring is kept within inner (sigma + skin), unless it is
   the particle itself or a bonded neighbour (|j - i| = 1 or n - 1); one of another ring
   within cut2. */
static inline __m256i keep_lanes(__m256 r2, __m256i j, __m256i c, __m256i p, __m256i i,
                                 __m256i f, __m256i fn, __m256i valid, __m256i nm1,
                                 __m256 cut2, __m256 inner) {
  const __m256i same = _mm256_andnot_si256(_mm256_cmpgt_epi32(f, j),
                                           _mm256_cmpgt_epi32(fn, j));
  const __m256i gap = _mm256_abs_epi32(_mm256_sub_epi32(j, i));
  const __m256i excluded = _mm256_or_si256(
      _mm256_cmpeq_epi32(c, p),
      _mm256_or_si256(_mm256_cmpeq_epi32(gap, _mm256_set1_epi32(1)),
                      _mm256_cmpeq_epi32(gap, nm1)));
  const __m256 limit = _mm256_blendv_ps(
      cut2, _mm256_blendv_ps(inner, _mm256_set1_ps(-1.0f), _mm256_castsi256_ps(excluded)),
      _mm256_castsi256_ps(same));
  return _mm256_and_si256(valid, _mm256_castps_si256(_mm256_cmp_ps(r2, limit, _CMP_LE_OQ)));
}

/* table_count_f32 with 8 sorted particles per AVX2 vector (hardware gathers of the
   candidates' coordinates and tags); the same words and counts, bit for bit. */
void table_count_avx2(const float* sx, const float* sy, const int32_t* tagged,
                      const int32_t* first, const int32_t* start, const int32_t* length,
                      int64_t P, int64_t n, float cut2, float same2, int64_t threads,
                      int64_t* words, int64_t* counts) {
  const float inner = same2 < cut2 ? same2 : cut2;
  const int64_t nvec = P / 8;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t v = 0; v < nvec; ++v) {
    const int64_t p0 = 8 * v;
    const __m256i tag_mask = _mm256_set1_epi32(1073741823);
    const __m256i nm1 = _mm256_set1_epi32((int32_t)n - 1);
    const __m256i vn = _mm256_set1_epi32((int32_t)n);
    const __m256 vcut = _mm256_set1_ps(cut2), vinner = _mm256_set1_ps(inner);
    const __m256i pv = _mm256_add_epi32(_mm256_set1_epi32((int32_t)p0),
                                        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
    const __m256 x = _mm256_loadu_ps(sx + p0), y = _mm256_loadu_ps(sy + p0);
    const __m256i i = _mm256_and_si256(_mm256_loadu_si256((const __m256i*)(tagged + p0)),
                                       tag_mask);
    const __m256i f = _mm256_loadu_si256((const __m256i*)(first + p0));
    const __m256i fn = _mm256_add_epi32(f, vn);
    int64_t total[8] = {0, 0, 0, 0, 0, 0, 0, 0};
    for (int r = 0; r < 5; ++r) {
      const __m256i s = _mm256_loadu_si256((const __m256i*)(start + r * P + p0));
      const __m256i len = _mm256_loadu_si256((const __m256i*)(length + r * P + p0));
      int32_t lens[8];
      _mm256_storeu_si256((__m256i*)lens, len);
      int32_t longest = 0;
      for (int l = 0; l < 8; ++l) longest = lens[l] > longest ? lens[l] : longest;
      __m256i lo = _mm256_setzero_si256(), hi = _mm256_setzero_si256();
      for (int32_t b = 0; b < longest; ++b) {
        const __m256i vb = _mm256_set1_epi32(b);
        const __m256i valid = _mm256_cmpgt_epi32(len, vb);
        const __m256i c = _mm256_blendv_epi8(pv, _mm256_add_epi32(s, vb), valid);
        const __m256 dx = _mm256_sub_ps(_mm256_i32gather_ps(sx, c, 4), x);
        const __m256 dy = _mm256_sub_ps(_mm256_i32gather_ps(sy, c, 4), y);
        const __m256 r2 = _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy));
        const __m256i j = _mm256_and_si256(_mm256_i32gather_epi32(tagged, c, 4), tag_mask);
        const __m256i keep = keep_lanes(r2, j, c, pv, i, f, fn, valid, nm1, vcut, vinner);
        const __m256i bit = _mm256_set1_epi32((int32_t)(1u << (b & 31)));
        if (b < 32) {
          lo = _mm256_or_si256(lo, _mm256_and_si256(keep, bit));
        } else {
          hi = _mm256_or_si256(hi, _mm256_and_si256(keep, bit));
        }
      }
      uint32_t l32[8], h32[8];
      _mm256_storeu_si256((__m256i*)l32, lo);
      _mm256_storeu_si256((__m256i*)h32, hi);
      for (int l = 0; l < 8; ++l) {
        const int64_t w = (int64_t)(((uint64_t)h32[l] << 32) | l32[l]);
        words[r * P + p0 + l] = w;
        total[l] += __builtin_popcountll((unsigned long long)w);
      }
    }
    int32_t is[8];
    _mm256_storeu_si256((__m256i*)is, i);
    for (int l = 0; l < 8; ++l) counts[is[l]] = total[l];
  }
  for (int64_t p = 8 * nvec; p < P; ++p) { /* the last particles: the scalar pass */
    count_one_f32(sx, sy, tagged, first, start, length, P, n, cut2, inner, p, words,
                  counts);
  }
}

/* table_count_f32 one particle at a time, its candidates 8 a vector: a stencil run is
   contiguous in the sorted order, so its coordinates and tags are plain (masked) loads,
   not gathers, and a run of up to 8 candidates is one vector. The same words and counts,
   bit for bit (the same float operations per candidate, no contraction). */
void table_count_runs(const float* sx, const float* sy, const int32_t* tagged,
                      const int32_t* first, const int32_t* start, const int32_t* length,
                      int64_t P, int64_t n, float cut2, float same2, int64_t threads,
                      int64_t* words, int64_t* counts) {
  /* words: P records of 8 int64 (one cache line): the 5 words, then the 5 runs' starts
     as int32 (table_fill_records reads one line per particle) */
  const float inner = same2 < cut2 ? same2 : cut2;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t p = 0; p < P; ++p) {
    int64_t* rec = words + 8 * p;
    int32_t* rec_start = (int32_t*)(rec + 5);
    const __m256i tag_mask = _mm256_set1_epi32(1073741823);
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const __m256i nm1 = _mm256_set1_epi32((int32_t)n - 1);
    const __m256 vcut = _mm256_set1_ps(cut2), vinner = _mm256_set1_ps(inner);
    const int32_t i = tagged[p] & 1073741823, f = first[p];
    const __m256 x = _mm256_set1_ps(sx[p]), y = _mm256_set1_ps(sy[p]);
    const __m256i vi = _mm256_set1_epi32(i), vf = _mm256_set1_epi32(f);
    const __m256i vfn = _mm256_set1_epi32(f + (int32_t)n);
    const __m256i vp = _mm256_set1_epi32((int32_t)p);
    int64_t total = 0;
    for (int r = 0; r < 5; ++r) {
      const int32_t s = start[r * P + p], len = length[r * P + p];
      int64_t w = 0;
      for (int32_t b0 = 0; b0 < len; b0 += 8) {
        const __m256i valid = _mm256_cmpgt_epi32(_mm256_set1_epi32(len - b0), lane);
        const __m256 cx = _mm256_maskload_ps(sx + s + b0, valid);
        const __m256 cy = _mm256_maskload_ps(sy + s + b0, valid);
        const __m256i j = _mm256_and_si256(
            _mm256_maskload_epi32((const int*)(tagged + s + b0), valid), tag_mask);
        const __m256 dx = _mm256_sub_ps(cx, x), dy = _mm256_sub_ps(cy, y);
        const __m256 r2 = _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy));
        const __m256i c = _mm256_add_epi32(_mm256_set1_epi32(s + b0), lane);
        const __m256i keep = keep_lanes(r2, j, c, vp, vi, vf, vfn, valid, nm1, vcut, vinner);
        w |= (int64_t)(uint32_t)_mm256_movemask_ps(_mm256_castsi256_ps(keep)) << b0;
      }
      rec[r] = w;
      rec_start[r] = s;
      total += __builtin_popcountll((unsigned long long)w);
    }
    counts[i] = total;
  }
}

/* Slot k (>= K0) of particle i into the overflow level that holds it, if any. */
static inline void put_overflow(int32_t slot, int64_t k, int64_t i, int64_t levels,
                                const int64_t* level_start, const int64_t* level_K,
                                const int64_t* level_Q, int32_t* const* level_table,
                                const int64_t* const* level_slot) {
  for (int64_t l = 0; l < levels; ++l) {
    const int64_t rank = k - level_start[l];
    const int64_t col = level_slot[l][i];
    if (rank >= 0 && rank < level_K[l] && col < level_Q[l]) {
      level_table[l][rank * level_Q[l] + col] = slot;
    }
  }
}

/* Particle i's kept candidates in run order (its 5 runs: words w5[r * ws], starts
   s5[r * ss]), written into column i of the main table and of the overflow levels; the
   sentinel P fills its main slots beyond its count. f: the first particle of i's ring. */
static inline void fill_particle(const int64_t* w5, int64_t ws, const int32_t* s5,
                                 int64_t ss, const int32_t* tagged, int32_t f, int64_t n,
                                 int64_t i, int64_t P, int64_t K0, int32_t* main_,
                                 int64_t levels, const int64_t* level_start,
                                 const int64_t* level_K, const int64_t* level_Q,
                                 int32_t* const* level_table,
                                 const int64_t* const* level_slot) {
  int64_t k = 0;
  for (int r = 0; r < 5; ++r) {
    int64_t w = w5[r * ws];
    const int32_t s = s5[r * ss];
    while (w) {
      const int b = __builtin_ctzll((unsigned long long)w);
      w &= w - 1;
      const int32_t tj = tagged[s + b], j = tj & 1073741823;
      const int32_t other = j < f || j >= f + n;
      const int32_t code = other + (other && (tj >> 30) > 0);
      const int32_t slot = j | (code << 29);
      if (k < K0) {
        main_[k * P + i] = slot;
      } else {
        put_overflow(slot, k, i, levels, level_start, level_K, level_Q, level_table,
                     level_slot);
      }
      ++k;
    }
  }
  for (; k < K0; ++k) main_[k * P + i] = (int32_t)P; /* the sentinel */
}

void table_fill(const int64_t* words, const int32_t* start, const int32_t* tagged,
                const int32_t* first, int64_t P, int64_t n, int64_t K0, int32_t* main_,
                int64_t levels, const int64_t* level_start, const int64_t* level_K,
                const int64_t* level_Q, int32_t* const* level_table,
                const int64_t* const* level_slot, int64_t threads, int32_t* inverse) {
  /* particle i's sorted position, so that the main table is written row by row in
     original order, sentinels included (measured no slower than the sorted order with
     scattered writes, or than a sorted pass followed by a permutation) */
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t p = 0; p < P; ++p) inverse[tagged[p] & 1073741823] = (int32_t)p;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t i = 0; i < P; ++i) {
    const int64_t p = inverse[i];
    if (i + 16 < P) { /* the words and runs of a particle 16 ahead: its sorted
                         position is scattered (measured: the fill 15% faster) */
      const int64_t pf = inverse[i + 16];
      for (int r = 0; r < 5; ++r) {
        __builtin_prefetch(&words[r * P + pf]);
        __builtin_prefetch(&start[r * P + pf]);
      }
    }
    fill_particle(words + p, P, start + p, P, tagged, first[p], n, i, P, K0, main_, levels,
                  level_start, level_K, level_Q, level_table, level_slot);
  }
}

/* compress_lut[m]: the lanes of the set bits of the 8-bit mask m, ascending, then 0s
   (the permutation that packs a vector's kept lanes to its front, in lane order) */
static int32_t compress_lut[256][8];
__attribute__((constructor)) static void init_compress_lut(void) {
  for (int m = 0; m < 256; ++m) {
    int k = 0;
    for (int b = 0; b < 8; ++b) {
      if ((m >> b) & 1) compress_lut[m][k++] = b;
    }
    for (; k < 8; ++k) compress_lut[m][k] = 0;
  }
}

/* table_fill from table_count_runs' records (each particle's words and run starts in
   one cache line, read together): the same table, bit for bit. Each run's kept
   candidates, 8 at a time, are made slots in a vector (fill_particle's slot rule) and
   packed to the front of a row buffer in bit order (compress_lut), so no branch is
   taken per neighbour; the buffer is then written as fill_particle writes its slots. */
void table_fill_records(const int64_t* records, const int32_t* tagged,
                        int64_t P, int64_t n, int64_t K0,
                        int32_t* main_, int64_t levels, const int64_t* level_start,
                        const int64_t* level_K, const int64_t* level_Q,
                        int32_t* const* level_table, const int64_t* const* level_slot,
                        int64_t threads, int32_t* inverse) {
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t p = 0; p < P; ++p) inverse[tagged[p] & 1073741823] = (int32_t)p;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t i = 0; i < P; ++i) {
    const int64_t p = inverse[i];
    if (i + 16 < P) __builtin_prefetch(&records[8 * (int64_t)inverse[i + 16]]);
    const int64_t* rec = records + 8 * p;
    const int32_t* rec_start = (const int32_t*)(rec + 5);
    /* i's ring's first particle is i - i % n (first[p], not read: one line less) */
    const int32_t f = (int32_t)(i - i % n);
    const __m256i vf = _mm256_set1_epi32(f), vfn = _mm256_set1_epi32(f + (int32_t)n);
    const __m256i tag_mask = _mm256_set1_epi32(1073741823), izero = _mm256_setzero_si256();
    const __m256i ione = _mm256_set1_epi32(1);
    const __m256i bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    int32_t buf[5 * 64 + 8];
    int64_t k = 0;
    for (int r = 0; r < 5; ++r) {
      uint64_t w = (uint64_t)rec[r];
      const int32_t* run = tagged + rec_start[r];
      for (; w; w >>= 8, run += 8) {
        const int m = (int)(w & 255u);
        const __m256i keep = _mm256_cmpeq_epi32(
            _mm256_and_si256(_mm256_set1_epi32(m), bits), bits);
        const __m256i tj = _mm256_maskload_epi32((const int*)run, keep);
        const __m256i j = _mm256_and_si256(tj, tag_mask);
        /* other = j < f || j >= f + n; code = other + (other && tj >> 30 > 0) */
        const __m256i other = _mm256_or_si256(_mm256_cmpgt_epi32(vf, j),
                                              _mm256_andnot_si256(_mm256_cmpgt_epi32(vfn, j),
                                                                  _mm256_set1_epi32(-1)));
        const __m256i type1 = _mm256_cmpgt_epi32(_mm256_srai_epi32(tj, 30), izero);
        const __m256i code = _mm256_and_si256(
            other, _mm256_add_epi32(ione, _mm256_and_si256(type1, ione)));
        const __m256i slot = _mm256_or_si256(j, _mm256_slli_epi32(code, 29));
        const __m256i perm = _mm256_loadu_si256((const __m256i*)compress_lut[m]);
        _mm256_storeu_si256((__m256i*)(buf + k), _mm256_permutevar8x32_epi32(slot, perm));
        k += __builtin_popcount((unsigned)m);
      }
    }
    const int64_t kept = k < K0 ? k : K0;
    for (int64_t m = 0; m < kept; ++m) main_[m * P + i] = buf[m];
    for (int64_t m = kept; m < K0; ++m) main_[m * P + i] = (int32_t)P; /* the sentinel */
    for (int64_t m = K0; m < k; ++m) {
      put_overflow(buf[m], m, i, levels, level_start, level_K, level_Q, level_table,
                   level_slot);
    }
  }
}
/* ---- the table build's cells (neighbors.cell_ids) ---- */
#define OMP(...) _Pragma(#__VA_ARGS__)
#define CELL_IDS(SUFFIX, REAL)                                                          \
int64_t cell_bounds_##SUFFIX(const REAL* pts, int64_t P, int64_t B, double cell,        \
                             int64_t threads, REAL* lo, double* top) {                  \
  /* per block b of the B equal blocks of P points: lo[2 b], lo[2 b + 1] = its least x  \
     and y; top[0], top[1] = the largest floor((x - lo) / cell), floor((y - lo) / cell) \
     of any block (in REAL, cell rounded to REAL as torch rounds a Python scalar: the   \
     largest of neighbors.cell_ids' floors, the floor being monotone); returns 1 when a \
     coordinate is not finite (nothing else is then meaningful) */                      \
  const REAL c = (REAL)cell;                                                            \
  const int64_t n = B > 0 ? P / B : 0;                                                  \
  double tx = 0.0, ty = 0.0;                                                            \
  int bad = 0;                                                                          \
  for (int64_t b = 0; b < B; ++b) {                                                     \
    const REAL* q = pts + 2 * b * n;                                                    \
    REAL x0 = INFINITY, y0 = INFINITY, x1 = -INFINITY, y1 = -INFINITY;                  \
    int nonfinite = 0;                                                                  \
    OMP(omp parallel for if (threads > 1 && n > 65536) num_threads(threads)             \
        reduction(min: x0, y0) reduction(max: x1, y1) reduction(|: nonfinite))          \
    for (int64_t i = 0; i < n; ++i) {                                                   \
      const REAL x = q[2 * i], y = q[2 * i + 1];                                        \
      nonfinite |= !isfinite(x) | !isfinite(y);                                         \
      x0 = x < x0 ? x : x0; x1 = x > x1 ? x : x1;                                       \
      y0 = y < y0 ? y : y0; y1 = y > y1 ? y : y1;                                       \
    }                                                                                   \
    bad |= nonfinite;                                                                   \
    lo[2 * b] = x0;                                                                     \
    lo[2 * b + 1] = y0;                                                                 \
    const double fx = (double)floor((x1 - x0) / c), fy = (double)floor((y1 - y0) / c);  \
    tx = fx > tx ? fx : tx;                                                             \
    ty = fy > ty ? fy : ty;                                                             \
  }                                                                                     \
  top[0] = tx;                                                                          \
  top[1] = ty;                                                                          \
  return bad;                                                                           \
}                                                                                       \
void cell_ids_##SUFFIX(const REAL* pts, int64_t P, int64_t B, double cell,              \
                       const REAL* lo, int64_t ncx, int64_t tile_w, int64_t tile_h,     \
                       int64_t cols, int64_t threads, int32_t* cid) {                   \
  /* neighbors.cell_ids: block b's points in cells floor((x - lo) / cell) from its own  \
     corner, moved by whole cells to its tile (column b % cols, row b / cols; tiles     \
     tile_w x tile_h cells apart), row major on a grid ncx cells wide */                \
  const REAL c = (REAL)cell;                                                            \
  const int64_t n = B > 0 ? P / B : 0;                                                  \
  for (int64_t b = 0; b < B; ++b) {                                                     \
    const REAL* q = pts + 2 * b * n;                                                    \
    const REAL x0 = lo[2 * b], y0 = lo[2 * b + 1];                                      \
    const int32_t ox = (int32_t)((b % cols) * tile_w);                                  \
    const int32_t oy = (int32_t)((b / cols) * tile_h);                                  \
    int32_t* out = cid + b * n;                                                         \
    OMP(omp parallel for if (threads > 1 && n > 16384) num_threads(threads)             \
        schedule(static))                                                               \
    for (int64_t i = 0; i < n; ++i) {                                                   \
      const int32_t cx = (int32_t)floor((q[2 * i] - x0) / c) + ox;                      \
      const int32_t cy = (int32_t)floor((q[2 * i + 1] - y0) / c) + oy;                  \
      out[i] = cx + (int32_t)ncx * cy;                                                  \
    }                                                                                   \
  }                                                                                     \
}

CELL_IDS(f32, float)
CELL_IDS(f64, double)

/* ---- the table build's cell sort and stencil runs (neighbors.cell_runs) ---- */
#define CELL_RUNS(SUFFIX, REAL)                                                         \
int64_t cell_runs_##SUFFIX(const REAL* pts, const int32_t* cid, int64_t P, int64_t ncx, \
                           int64_t ncy, int64_t reach, int64_t threads, int32_t* order, \
                           REAL* sx, REAL* sy, int32_t* start, int32_t* length,         \
                           int32_t* starts, int32_t* ends) {                            \
  /* the stable counting sort of the points by cell id (row major, ncx x ncy), the     \
     sorted coordinates, each cell's first and one-past-last sorted position, and per  \
     sorted point the run (start, length) of each of its 2 reach + 1 stencil rows, as  \
     neighbors.cell_sort and stencil_runs give them; -2 when out of memory */           \
  const int64_t ncell = ncx * ncy;                                                      \
  int32_t* cursor = malloc(sizeof(int32_t) * (size_t)(ncell > 0 ? ncell : 1));          \
  if (cursor == NULL) return -2;                                                        \
  for (int64_t c = 0; c < ncell; ++c) ends[c] = 0;                                      \
  for (int64_t i = 0; i < P; ++i) ++ends[cid[i]];                                       \
  int32_t total = 0;                                                                    \
  for (int64_t c = 0; c < ncell; ++c) {                                                 \
    starts[c] = total;                                                                  \
    cursor[c] = total;                                                                  \
    total += ends[c];                                                                   \
    ends[c] = total;                                                                    \
  }                                                                                     \
  for (int64_t i = 0; i < P; ++i) {                                                     \
    const int32_t q = cursor[cid[i]]++;                                                 \
    order[q] = (int32_t)i;                                                              \
    sx[q] = pts[2 * i];                                                                 \
    sy[q] = pts[2 * i + 1];                                                             \
  }                                                                                     \
  free(cursor);                                                                         \
  const int32_t nx = (int32_t)ncx, ny = (int32_t)ncy, rc = (int32_t)reach;              \
  _Pragma("omp parallel for if (threads > 1) num_threads(threads) schedule(static)")    \
  for (int64_t q = 0; q < P; ++q) {                                                     \
    const int32_t sc = cid[order[q]], scy = sc / nx, scx = sc - scy * nx;               \
    const int32_t left = scx - rc > 0 ? scx - rc : 0;                                   \
    const int32_t right = scx + rc < nx - 1 ? scx + rc : nx - 1;                        \
    for (int32_t d = 0; d <= 2 * rc; ++d) {                                             \
      const int32_t ry = scy + d - rc;                                                  \
      const int32_t row = (ry < 0 ? 0 : (ry > ny - 1 ? ny - 1 : ry)) * nx;              \
      const int32_t s0 = starts[left + row];                                            \
      start[d * P + q] = s0;                                                            \
      length[d * P + q] = (ry >= 0 && ry < ny) ? ends[right + row] - s0 : 0;            \
    }                                                                                   \
  }                                                                                     \
  return 0;                                                                             \
}

CELL_RUNS(f32, float)
CELL_RUNS(f64, double)

/* ---- the records: the ring-contact table and its clusters (observables.py) ---- */
#define RING_KERNELS(SUFFIX, REAL)                                                      \
int64_t ring_contacts_##SUFFIX(const REAL* cx, const REAL* cy, const int64_t* sys,      \
                               int64_t R, int64_t B, double cut2, double cell,          \
                               int64_t max_cells, int64_t W, int64_t threads,           \
                               int64_t* table) {                                        \
  /* the rings j != i with (x_j - x_i)^2 + (y_j - y_i)^2 <= cut2 (in REAL, cut2 rounded \
     to REAL as torch rounds a Python scalar) and sys[j] == sys[i], as the (R, W) table \
     (rows ascending, padded with R); returns the largest count of a row (a row longer  \
     than W is cut: call again with W that large). Candidates come from a grid of cells \
     of side `cell` per system (a 3 x 3 stencil); -1 when the grid would have more than \
     max_cells cells, -2 when out of memory. */                                         \
  const REAL c2 = (REAL)cut2;                                                           \
  double x0 = INFINITY, y0 = INFINITY, x1 = -INFINITY, y1 = -INFINITY;                  \
  for (int64_t i = 0; i < R; ++i) {                                                     \
    const double x = (double)cx[i], y = (double)cy[i];                                  \
    x0 = x < x0 ? x : x0; x1 = x > x1 ? x : x1;                                         \
    y0 = y < y0 ? y : y0; y1 = y > y1 ? y : y1;                                         \
  }                                                                                     \
  const double gx = floor((x1 - x0) / cell) + 1.0, gy = floor((y1 - y0) / cell) + 1.0;  \
  if (!(gx * gy * (double)B <= (double)max_cells)) return -1;                           \
  const int64_t G0 = (int64_t)gx, G1 = (int64_t)gy, ncell = B * G0 * G1;                \
  int64_t* cell_of = malloc(sizeof(int64_t) * (size_t)(4 * R + ncell + 1));            \
  REAL* sorted = malloc(sizeof(REAL) * (size_t)(2 * R + 1));                            \
  if (cell_of == NULL || sorted == NULL) { free(cell_of); free(sorted); return -2; }    \
  int64_t* order = cell_of + R;                                                         \
  int64_t* ix_of = order + R;                                                           \
  int64_t* iy_of = ix_of + R;                                                           \
  int64_t* head = iy_of + R; /* ncell + 1 starts */                                     \
  for (int64_t c = 0; c <= ncell; ++c) head[c] = 0;                                     \
  for (int64_t i = 0; i < R; ++i) {                                                     \
    int64_t ix = (int64_t)floor(((double)cx[i] - x0) / cell);                           \
    int64_t iy = (int64_t)floor(((double)cy[i] - y0) / cell);                           \
    ix_of[i] = ix < 0 ? 0 : (ix >= G0 ? G0 - 1 : ix);                                   \
    iy_of[i] = iy < 0 ? 0 : (iy >= G1 ? G1 - 1 : iy);                                   \
    cell_of[i] = ((sys ? sys[i] : 0) * G0 + ix_of[i]) * G1 + iy_of[i];                  \
    ++head[cell_of[i] + 1];                                                             \
  }                                                                                     \
  for (int64_t c = 0; c < ncell; ++c) head[c + 1] += head[c];                           \
  for (int64_t i = 0; i < R; ++i) order[head[cell_of[i]]++] = i; /* ascending in cell */\
  for (int64_t c = ncell; c > 0; --c) head[c] = head[c - 1];                            \
  head[0] = 0;                                                                          \
  REAL* sx = sorted;                                                                    \
  REAL* sy = sorted + R;                                                                \
  for (int64_t m = 0; m < R; ++m) { sx[m] = cx[order[m]]; sy[m] = cy[order[m]]; }       \
  int64_t widest = 0;                                                                   \
  _Pragma("omp parallel for if (threads > 1) num_threads(threads) reduction(max: widest)") \
  for (int64_t i = 0; i < R; ++i) {                                                     \
    const int64_t ix = ix_of[i], iy = iy_of[i], base = cell_of[i] - ix * G1 - iy;       \
    const REAL xi = cx[i], yi = cy[i];                                                  \
    int64_t* row = table + i * W;                                                       \
    int64_t k = 0;                                                                      \
    for (int64_t ax = ix - 1; ax <= ix + 1; ++ax) {                                     \
      if (ax < 0 || ax >= G0) continue;                                                 \
      const int64_t lo = iy > 0 ? iy - 1 : 0, hi = iy + 1 < G1 ? iy + 1 : G1 - 1;       \
      /* the cells (ax, lo..hi) are consecutive: one run of sorted rings */             \
      for (int64_t m = head[base + ax * G1 + lo]; m < head[base + ax * G1 + hi + 1]; ++m) { \
        const REAL dx = sx[m] - xi, dy = sy[m] - yi;                                    \
        if (!(dx * dx + dy * dy <= c2)) continue;                                       \
        const int64_t j = order[m];                                                     \
        if (j == i) continue;                                                           \
        if (k < W) {                                                                    \
          int64_t q = k; /* insertion: the row stays ascending */                       \
          while (q > 0 && row[q - 1] > j) { row[q] = row[q - 1]; --q; }                 \
          row[q] = j;                                                                   \
        }                                                                               \
        ++k;                                                                            \
      }                                                                                 \
    }                                                                                   \
    for (int64_t q = k; q < W; ++q) row[q] = R;                                         \
    widest = k > widest ? k : widest;                                                   \
  }                                                                                     \
  free(cell_of);                                                                        \
  free(sorted);                                                                         \
  return widest;                                                                        \
}

RING_KERNELS(f32, float)
RING_KERNELS(f64, double)

static int64_t root_of(int64_t* parent, int64_t a) {
  while (parent[a] != a) { parent[a] = parent[parent[a]]; a = parent[a]; }
  return a;
}

void ring_components(const int64_t* table, int64_t R, int64_t W, const uint8_t* active,
                     int64_t* labels) {
  /* union-find over the edges of `table` (R, W) between two active rings, each root
     the smallest ring of its tree; labels: that root, -1 for an inactive ring */
  for (int64_t i = 0; i < R; ++i) labels[i] = i;
  for (int64_t i = 0; i < R; ++i) {
    if (!active[i]) continue;
    for (int64_t k = 0; k < W; ++k) {
      const int64_t j = table[i * W + k];
      if (j < 0 || j >= R || !active[j]) continue;
      const int64_t a = root_of(labels, i), b = root_of(labels, j);
      if (a < b) labels[b] = a; else if (b < a) labels[a] = b;
    }
  }
  /* no active tree passes through an inactive ring: one pass writes both */
  for (int64_t i = 0; i < R; ++i) labels[i] = active[i] ? root_of(labels, i) : -1;
}

/* ---- the overflow levels' columns and the per-replica splice (step_table) ---- */
int64_t overflow_columns(const int64_t* counts, int64_t P, int64_t start, int64_t Q,
                         int64_t* rows, int64_t* slot) {
  /* step_table.overflow_columns: the particles with more than `start` neighbours in
     ascending order, padded with P to Q; each particle's column (Q: none). Returns how
     many there are (-1, nothing written past Q, when more than Q) */
  int64_t q = 0;
  for (int64_t p = 0; p < P; ++p) {
    if (counts[p] > start) {
      if (q >= Q) return -1;
      rows[q] = p;
      slot[p] = q++;
    } else {
      slot[p] = Q;
    }
  }
  for (int64_t c = q; c < Q; ++c) rows[c] = P;
  return q;
}

void splice_main(const int32_t* old, const int32_t* part, int64_t K0, int64_t P,
                 int64_t m, const int64_t* owner, int64_t threads, int32_t* out) {
  /* step_table.splice_replicas' main table (K0, P): replica b's columns from the part
     (block owner[b] >= 0 of it, (K0, S m), its indices shifted to b's, its sentinel
     S m to P) or from the old table (owner[b] < 0; nothing to copy when out is old:
     the splice in place) */
  const int64_t B = P / m;
  int64_t S = 0;
  for (int64_t b = 0; b < B; ++b) S += owner[b] >= 0;
  const int64_t Ps = S * m;
  _Pragma("omp parallel for if (threads > 1) num_threads(threads) schedule(static)")
  for (int64_t kb = 0; kb < K0 * B; ++kb) {
    const int64_t k = kb / B, b = kb % B, s = owner[b];
    int32_t* dst = out + k * P + b * m;
    if (s < 0) {
      const int32_t* src = old + k * P + b * m;
      if (src != dst)
        for (int64_t i = 0; i < m; ++i) dst[i] = src[i];
    } else {
      const int32_t* src = part + k * Ps + s * m;
      const int32_t shift = (int32_t)((b - s) * m), none = (int32_t)Ps;
      for (int64_t i = 0; i < m; ++i)
        dst[i] = src[i] == none ? (int32_t)P : src[i] + shift;
    }
  }
}

void splice_level(const int32_t* old, int64_t q_old, const int64_t* old_slot,
                  const int32_t* part, int64_t q_part, const int64_t* part_slot,
                  int64_t K, int64_t K_old, const int64_t* rows, int64_t Q, int64_t P,
                  int64_t m, const int64_t* owner, int32_t* out) {
  /* step_table.splice_replicas' level table (K, Q): the column of particle rows[c]
     from the part (its replica's owner >= 0: the part's column of the particle, its
     indices shifted, the part's sentinel to P) or from the old level (its first K_old
     rows; the others, and padding columns, sentinels) */
  int64_t S = 0;
  for (int64_t b = 0; b < P / m; ++b) S += owner[b] >= 0;
  const int32_t none = (int32_t)(S * m);
  for (int64_t c = 0; c < Q; ++c) {
    const int64_t p = rows[c];
    const int64_t b = p < P ? p / m : 0, s = p < P ? owner[b] : -1;
    if (p < P && s >= 0) {
      const int64_t col = part_slot[s * m + p % m];
      const int32_t shift = (int32_t)((b - s) * m);
      for (int64_t k = 0; k < K; ++k) {
        const int32_t v = part[k * q_part + col];
        out[k * Q + c] = v == none ? (int32_t)P : v + shift;
      }
    } else {
      const int64_t col = p < P ? old_slot[p] : q_old;
      for (int64_t k = 0; k < K; ++k)
        out[k * Q + c] = (col < q_old && k < K_old) ? old[k * q_old + col] : (int32_t)P;
    }
  }
}
/* The rest of the step after the pair sums, in C: kernels.ring_forces (the forces along
   the rings, from the wall and of the area term) and integrate.euler_update (the
   Euler-Maruyama move and each replica's largest squared displacement from the list's
   reference positions), operation by operation as the torch code computes them and
   inductor compiles them (the same IEEE operations in the same order, no FMA
   contraction, its NaN-propagating maximum; cosf and sinf are the C library's, as in
   inductor's code). xs, ys point at particle 0 of the padded planes [n pad | P particles
   | sentinel | n pad], so xs[i - n .. i + n] may be read for every particle i; sums
   (4, P) are step_pair_sums'. 8 particles a vector in flat order (lanes may span rings);
   each thread takes a contiguous share of the vectors. Pass 1, ring by ring: the area
   term ga (the sum of x_i y_{i+1} - x_{i+1} y_i in kernels.ring_sum's order) and the
   heading v0 (cos theta, sin theta); pass 2: the forces and the move. A ring's values
   are broadcast (rings of n >= 8: a vector spans at most two) or gathered.
   c: -1/sigma, R0, wall band, -wall stiffness, eps_P/l0, 1/l0, -eps_A/(2 A0), 1/A0, dt,
   mu. scratch: 3 R + threads * replicas floats. x_new, reference: (P, 2) interleaved;
   d2: (replicas,). */
typedef struct {  /* the lanes of the vector at particle i: valid, ring (r0 + q), ends */
  __m256i valid, ring;
  __m256 first, last, next;  /* next: lanes of ring r0 + 1 */
} ring_lanes;

static inline ring_lanes lanes_at(int64_t i, int64_t P, int64_t n, int64_t r0, int64_t j0) {
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256i jl = _mm256_add_epi32(_mm256_set1_epi32((int)j0), lane);
  __m256i q = _mm256_setzero_si256();  /* the ring ends lane l passes: j0 + 7 < n + 8 */
  for (int64_t e = n; e < j0 + 8; e += n)
    q = _mm256_sub_epi32(q, _mm256_cmpgt_epi32(jl, _mm256_set1_epi32((int)(e - 1))));
  const __m256i place = _mm256_sub_epi32(jl, _mm256_mullo_epi32(q, _mm256_set1_epi32((int)n)));
  ring_lanes l;
  l.valid = _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(P - i)), lane);
  l.ring = _mm256_add_epi32(_mm256_set1_epi32((int)r0), q);
  l.first = _mm256_castsi256_ps(_mm256_cmpeq_epi32(place, _mm256_setzero_si256()));
  l.last = _mm256_castsi256_ps(_mm256_cmpeq_epi32(place, _mm256_set1_epi32((int)(n - 1))));
  l.next = _mm256_castsi256_ps(_mm256_cmpeq_epi32(q, _mm256_set1_epi32(1)));
  return l;
}

/* v[ring of each lane * stride]: two broadcasts where the vector spans at most two rings */
static inline __m256 per_ring(const float* v, int64_t stride, const ring_lanes* l, int64_t n,
                              int64_t r0, int64_t R) {
  if (n >= 8) {
    const int64_t r1 = r0 + 1 < R ? r0 + 1 : r0;
    return _mm256_blendv_ps(_mm256_set1_ps(v[r0 * stride]), _mm256_set1_ps(v[r1 * stride]),
                            l->next);
  }
  return _mm256_mask_i32gather_ps(_mm256_setzero_ps(), v,
                                  _mm256_mullo_epi32(l->ring, _mm256_set1_epi32((int)stride)),
                                  _mm256_castsi256_ps(l->valid), 4);
}

/* Pass 1 of the ring step for ring r: its area term ga (the sum of x_i y_{i+1} -
   x_{i+1} y_i in kernels.ring_sum's order) and its heading v0 (cos theta, sin theta). */
static inline void ring_terms(const float* xs, const float* ys, const float* theta,
                              const float* v0, int64_t r, int64_t n, float c_ga,
                              float inv_A0, float* ga, float* hx, float* hy) {
  const float* x = xs + r * n;
  const float* y = ys + r * n;
  float s = x[0] * y[1] - x[1] * y[0];
  for (int64_t j = 1; j < n - 1; ++j) s = s + (x[j] * y[j + 1] - x[j + 1] * y[j]);
  s = s + (x[n - 1] * y[0] - x[0] * y[n - 1]);
  ga[r] = c_ga * ((0.5f * s) * inv_A0 - 1.0f);
  hx[r] = cosf(theta[r]) * v0[r];
  hy[r] = sinf(theta[r]) * v0[r];
}

typedef struct {  /* one thread's running largest d2: of replica rep (ends at particle
                     end) so far in acc, per replica in mine */
  __m256 acc;
  int64_t rep, end, span;
  float* mine;
} worst_d2;

/* Pass 2 of the ring step for the 8 particles at i (lanes l, sums s): the forces, the
   move into x_new and their squared displacements into w. */
static inline __attribute__((always_inline)) void ring_move(
    const float* xs, const float* ys, pair_lanes s, const float* lam_rows,
    const float* ga, const float* hx, const float* hy, const float* reference, int64_t i,
    int64_t P, int64_t R, int64_t n, int64_t r0, const ring_lanes* l, const float* c,
    float* x_new, worst_d2* w) {
  const float neg_inv_s = c[0], R0 = c[1], band = c[2], neg_ws = c[3], eps_P_l0 = c[4],
              inv_l0 = c[5], dt = c[8], mu = c[9];
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  const __m256i valid = l->valid;
  const __m256 xx = _mm256_maskload_ps(xs + i, valid);
  const __m256 yy = _mm256_maskload_ps(ys + i, valid);
  const __m256 xp = _mm256_blendv_ps(_mm256_maskload_ps(xs + i - 1, valid),
                                     _mm256_maskload_ps(xs + i + n - 1, valid), l->first);
  const __m256 yp = _mm256_blendv_ps(_mm256_maskload_ps(ys + i - 1, valid),
                                     _mm256_maskload_ps(ys + i + n - 1, valid), l->first);
  const __m256 xn = _mm256_blendv_ps(_mm256_maskload_ps(xs + i + 1, valid),
                                     _mm256_maskload_ps(xs + i + 1 - n, valid), l->last);
  const __m256 yn = _mm256_blendv_ps(_mm256_maskload_ps(ys + i + 1, valid),
                                     _mm256_maskload_ps(ys + i + 1 - n, valid), l->last);
  const __m256 vis = _mm256_set1_ps(neg_inv_s);
  const __m256 fpx = _mm256_mul_ps(vis, s.fx), fpy = _mm256_mul_ps(vis, s.fy);
  const __m256 n1 = s.n1, na = s.na;
  /* wall and the contact-averaged tension */
  const __m256 rn = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(xx, xx), _mm256_mul_ps(yy, yy)));
  const __m256 wall = _mm256_and_ps(_mm256_cmp_ps(_mm256_sub_ps(_mm256_set1_ps(R0), rn),
                                                  _mm256_set1_ps(band), _CMP_LE_OQ), one);
  const __m256 L0 = per_ring(lam_rows, 3, l, n, r0, R);
  const __m256 L1 = per_ring(lam_rows + 1, 3, l, n, r0, R);
  const __m256 L2 = per_ring(lam_rows + 2, 3, l, n, r0, R);
  const __m256 total = _mm256_add_ps(
      _mm256_add_ps(_mm256_mul_ps(n1, L0), _mm256_mul_ps(_mm256_sub_ps(na, n1), L1)),
      _mm256_mul_ps(wall, L2));
  const __m256 count = _mm256_add_ps(na, wall);
  const __m256 lam = _mm256_blendv_ps(zero, _mm256_div_ps(total, max_nan(count, one)),
                                      _mm256_cmp_ps(count, zero, _CMP_GT_OQ));
  const __m256 wf = _mm256_div_ps(
      _mm256_mul_ps(_mm256_set1_ps(neg_ws), max_nan(_mm256_sub_ps(rn, _mm256_set1_ps(R0)), zero)),
      max_nan(rn, _mm256_set1_ps(1e-30f)));
  /* bonds: perimeter + tension */
  const __m256 bx = _mm256_sub_ps(xx, xp), by = _mm256_sub_ps(yy, yp);
  const __m256 length = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(bx, bx), _mm256_mul_ps(by, by)));
  const __m256 ux = _mm256_div_ps(bx, length), uy = _mm256_div_ps(by, length);
  const __m256 bxn = _mm256_sub_ps(xn, xx), byn = _mm256_sub_ps(yn, yy);
  const __m256 length_n = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(bxn, bxn),
                                                       _mm256_mul_ps(byn, byn)));
  const __m256 uxn = _mm256_div_ps(bxn, length_n), uyn = _mm256_div_ps(byn, length_n);
  const __m256 vP = _mm256_set1_ps(eps_P_l0), vl0 = _mm256_set1_ps(inv_l0);
  const __m256 cn = _mm256_add_ps(
      _mm256_mul_ps(vP, _mm256_sub_ps(_mm256_mul_ps(length_n, vl0), one)), lam);
  const __m256 cs = _mm256_add_ps(
      _mm256_mul_ps(vP, _mm256_sub_ps(_mm256_mul_ps(length, vl0), one)), lam);
  /* the area term */
  const __m256 g = per_ring(ga, 1, l, n, r0, R);
  const __m256 fx = _mm256_add_ps(
      _mm256_add_ps(_mm256_sub_ps(_mm256_add_ps(fpx, _mm256_mul_ps(cn, uxn)),
                                  _mm256_mul_ps(cs, ux)),
                    _mm256_mul_ps(g, _mm256_sub_ps(yn, yp))),
      _mm256_mul_ps(wf, xx));
  const __m256 fy = _mm256_add_ps(
      _mm256_add_ps(_mm256_sub_ps(_mm256_add_ps(fpy, _mm256_mul_ps(cn, uyn)),
                                  _mm256_mul_ps(cs, uy)),
                    _mm256_mul_ps(g, _mm256_sub_ps(xp, xn))),
      _mm256_mul_ps(wf, yy));
  /* the move: x + dt (v0 n + mu F), stored as (x, y) pairs */
  const __m256 vdt = _mm256_set1_ps(dt), vmu = _mm256_set1_ps(mu);
  const __m256 nx = _mm256_add_ps(xx, _mm256_mul_ps(_mm256_add_ps(
      per_ring(hx, 1, l, n, r0, R), _mm256_mul_ps(fx, vmu)), vdt));
  const __m256 ny = _mm256_add_ps(yy, _mm256_mul_ps(_mm256_add_ps(
      per_ring(hy, 1, l, n, r0, R), _mm256_mul_ps(fy, vmu)), vdt));
  const __m256 lo = _mm256_unpacklo_ps(nx, ny), hi = _mm256_unpackhi_ps(nx, ny);
  const __m256 a = _mm256_permute2f128_ps(lo, hi, 0x20);  /* particles 0-3 */
  const __m256 b = _mm256_permute2f128_ps(lo, hi, 0x31);  /* particles 4-7 */
  const int64_t m = P - i < 8 ? P - i : 8;
  const __m256i pair_lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256i va = _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(2 * m)), pair_lane);
  const __m256i vb = _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(2 * m - 8)), pair_lane);
  _mm256_maskstore_ps(x_new + 2 * i, va, a);
  _mm256_maskstore_ps(x_new + 2 * i + 8, vb, b);
  /* d2 = |x_new - reference|^2, largest per replica */
  const __m256 ra = _mm256_maskload_ps(reference + 2 * i, va);
  const __m256 rb = _mm256_maskload_ps(reference + 2 * i + 8, vb);
  const __m256 rx = _mm256_castpd_ps(_mm256_permute4x64_pd(
      _mm256_castps_pd(_mm256_shuffle_ps(ra, rb, 0x88)), 0xD8));
  const __m256 ry = _mm256_castpd_ps(_mm256_permute4x64_pd(
      _mm256_castps_pd(_mm256_shuffle_ps(ra, rb, 0xDD)), 0xD8));
  const __m256 dx = _mm256_sub_ps(nx, rx), dy = _mm256_sub_ps(ny, ry);
  const __m256 dd = _mm256_and_ps(_mm256_castsi256_ps(valid), _mm256_add_ps(
      _mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)));
  if (i + 8 <= w->end) {
    w->acc = max_nan(w->acc, dd);
  } else {  /* the last vector, or one that reaches into the next replica(s) */
    float lanes_dd[8];
    _mm256_storeu_ps(lanes_dd, dd);
    float m8 = 0.0f;
    for (int k = 0; k < 8; ++k) m8 = scalar_max(m8, ((float*)&w->acc)[k]);
    for (int64_t k = 0; k < m; ++k) {
      for (; i + k >= w->end; w->end += w->span) {
        w->mine[w->rep] = scalar_max(w->mine[w->rep], m8);
        m8 = 0.0f;
        ++w->rep;
      }
      m8 = scalar_max(m8, lanes_dd[k]);
    }
    w->mine[w->rep] = scalar_max(w->mine[w->rep], m8);
    w->acc = zero;
  }
}

/* The replica maxima: each thread's last accumulator, then (one thread, after all) the
   largest over the threads into d2. */
static inline void worst_close(worst_d2* w, int64_t replicas, const float* worst, int nt,
                               float* d2) {
  if (w->rep < replicas) {
    float m8 = 0.0f;
    for (int k = 0; k < 8; ++k) m8 = scalar_max(m8, ((float*)&w->acc)[k]);
    w->mine[w->rep] = scalar_max(w->mine[w->rep], m8);
  }
#pragma omp barrier
#pragma omp single
  for (int64_t b = 0; b < replicas; ++b) {
    float m = worst[b];
    for (int t = 1; t < nt; ++t) m = scalar_max(m, worst[t * replicas + b]);
    d2[b] = m;
  }
}

/* A thread's share of the vectors [v_lo, v_hi), its first ring and place, its d2 state. */
#define THREAD_SHARE                                                                    \
  const int nt = omp_get_num_threads(), tid = omp_get_thread_num();                     \
  const int64_t v_lo = nvec * tid / nt, v_hi = nvec * (tid + 1) / nt;                   \
  int64_t r0 = 8 * v_lo / n, j0 = 8 * v_lo % n;                                         \
  worst_d2 w = {_mm256_setzero_ps(), 8 * v_lo / span, (8 * v_lo / span + 1) * span,     \
                span, worst + tid * replicas};                                          \
  for (int64_t b = 0; b < replicas; ++b) w.mine[b] = 0.0f;

void ring_step(const float* xs, const float* ys, const float* sums, const float* lam_rows,
               const float* theta, const float* v0, const float* reference, int64_t R,
               int64_t n, int64_t replicas, const float* c, int64_t threads, float* scratch,
               float* x_new, float* d2) {
  const int64_t P = R * n, nvec = (P + 7) / 8, span = P / replicas;
  float* ga = scratch;
  float* hx = scratch + R;
  float* hy = scratch + 2 * R;
  float* worst = scratch + 3 * R;  /* [thread][replica] */
#pragma omp parallel if (threads > 1) num_threads(threads)
  {
#pragma omp for schedule(static)
    for (int64_t r = 0; r < R; ++r) ring_terms(xs, ys, theta, v0, r, n, c[6], c[7], ga, hx, hy);
    THREAD_SHARE
    for (int64_t v = v_lo; v < v_hi; ++v) {
      const int64_t i = 8 * v;
      const ring_lanes l = lanes_at(i, P, n, r0, j0);
      const pair_lanes s = {_mm256_maskload_ps(sums + i, l.valid),
                            _mm256_maskload_ps(sums + P + i, l.valid),
                            _mm256_maskload_ps(sums + 2 * P + i, l.valid),
                            _mm256_maskload_ps(sums + 3 * P + i, l.valid)};
      ring_move(xs, ys, s, lam_rows, ga, hx, hy, reference, i, P, R, n, r0, &l, c, x_new, &w);
      for (j0 += 8; j0 >= n; j0 -= n) ++r0;
    }
    worst_close(&w, replicas, worst, nt, d2);
  }
}

/* The whole step in one pass over the particles: each overflow level's pair sums first
   (into scratch), then for 8 particles at a time the main table's sums, each level's
   added back through its slot (+0.0 without a column, level by level, as
   step_pair_sums), the ring forces and the move (ring_step), so that the sums never go
   to memory. The same values as step_pair_sums then ring_step, bit for bit, from the
   positions x (P, 2), whose padded planes it makes first. pc: the constants of
   pair_sums; c: ring_step's. scratch: 2 (P + 2 n + 1) + 4 (sum of the levels' Q) + 3 R
   + threads * replicas floats. */
void step_fused(const float* x, float sentinel, const int32_t* main_pk, int64_t K0,
                int64_t levels, const int32_t* const* level_pk, const int64_t* level_K,
                const int64_t* level_Q, const int64_t* const* level_rows,
                const int64_t* const* level_slot, const float* pc, const float* lam_rows,
                const float* theta, const float* v0, const float* reference, int64_t R,
                int64_t n, int64_t replicas, const float* c, int64_t threads,
                float* scratch, float* x_new, float* d2) {
  const int64_t P = R * n, nvec = (P + 7) / 8, span = P / replicas;
  float* xb = scratch;  /* the padded planes of kernels.padded_planes */
  float* yb = scratch + P + 2 * n + 1;
  const float* xs = xb + n;
  const float* ys = yb + n;
  for (int64_t j = 0; j < n; ++j) xb[j] = yb[j] = xb[n + P + 1 + j] = yb[n + P + 1 + j] = 0.0f;
  xb[n + P] = yb[n + P] = sentinel;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t i = 0; i < P; ++i) {
    xb[n + i] = x[2 * i];
    yb[n + i] = x[2 * i + 1];
  }
  float* level_sums = yb + P + 2 * n + 1;
  int64_t total_q = 0;
  for (int64_t lv = 0; lv < levels; ++lv) {
    pair_sums(xs, ys, level_pk[lv], level_rows[lv], level_K[lv], level_Q[lv], pc[0], pc[1],
              pc[2], pc[3], pc[4], pc[5], threads, level_sums + 4 * total_q);
    total_q += level_Q[lv];
  }
  float* ga = level_sums + 4 * total_q;
  float* hx = ga + R;
  float* hy = ga + 2 * R;
  float* worst = ga + 3 * R;
#pragma omp parallel if (threads > 1) num_threads(threads)
  {
#pragma omp for schedule(static)
    for (int64_t r = 0; r < R; ++r) ring_terms(xs, ys, theta, v0, r, n, c[6], c[7], ga, hx, hy);
    THREAD_SHARE
    for (int64_t v = v_lo; v < v_hi; ++v) {
      const int64_t i = 8 * v;
      const ring_lanes l = lanes_at(i, P, n, r0, j0);
      const __m256 px = _mm256_maskload_ps(xs + i, l.valid);
      const __m256 py = _mm256_maskload_ps(ys + i, l.valid);
      pair_lanes s = i + 8 <= P
          ? pair_vec(xs, ys, main_pk, K0, P, i, px, py, l.valid, 1, pc[0], pc[1], pc[2],
                     pc[3], pc[4], pc[5])
          : pair_vec(xs, ys, main_pk, K0, P, i, px, py, l.valid, 0, pc[0], pc[1], pc[2],
                     pc[3], pc[4], pc[5]);
      if (levels) {  /* each level's sums added back, lane by lane */
        float lane_sums[4][8];
        _mm256_storeu_ps(lane_sums[0], s.fx);
        _mm256_storeu_ps(lane_sums[1], s.fy);
        _mm256_storeu_ps(lane_sums[2], s.n1);
        _mm256_storeu_ps(lane_sums[3], s.na);
        const float* ls = level_sums;
        for (int64_t lv = 0; lv < levels; ++lv) {
          const int64_t Q = level_Q[lv];
          const int64_t* slot = level_slot[lv];
          for (int64_t k = 0; k < 8 && i + k < P; ++k) {
            const int64_t col = slot[i + k];
            for (int q = 0; q < 4; ++q)
              lane_sums[q][k] = lane_sums[q][k] + (col < Q ? ls[q * Q + col] : 0.0f);
          }
          ls += 4 * Q;
        }
        s.fx = _mm256_loadu_ps(lane_sums[0]);
        s.fy = _mm256_loadu_ps(lane_sums[1]);
        s.n1 = _mm256_loadu_ps(lane_sums[2]);
        s.na = _mm256_loadu_ps(lane_sums[3]);
      }
      ring_move(xs, ys, s, lam_rows, ga, hx, hy, reference, i, P, R, n, r0, &l, c, x_new, &w);
      for (j0 += 8; j0 >= n; j0 -= n) ++r0;
    }
    worst_close(&w, replicas, worst, nt, d2);
  }
}

/* torch.randn's float64 normals on the CPU (ATen's normal_fill) from its uniforms: for
   each of B replicas, n normals (n >= 16) from the `stride` uniforms u[b * stride ..]
   (torch.rand of the replica's generator: n of them, and 16 more when n % 16 != 0),
   block by block of 16: z[j] = sqrt(-2 log(1 - u[j])) cos(2 pi u[j + 8]) and z[j + 8]
   the same with sin, j < 8; a last, partial block is made from the 16 extra uniforms
   over the last 16 places. The same operations in the same order (the C library's
   log, cos, sin, no FMA), so the same bits; written as float (the float64 draw rounded,
   as torch's .to) or as double. */
static inline void normal_block(const double* u, double* z) {
  for (int j = 0; j < 8; ++j) {
    const double u1 = 1 - u[j];
    const double u2 = u[j + 8];
    const double radius = sqrt(-2 * log(u1));
    const double theta = 2.0 * 3.14159265358979323846 * u2;
    z[j] = radius * cos(theta) * 1.0 + 0.0;
    z[j + 8] = radius * sin(theta) * 1.0 + 0.0;
  }
}

void normals(const double* u, int64_t B, int64_t n, int64_t stride, int64_t threads,
             float* out32, double* out64) {
  const int64_t blocks = n / 16, parts = blocks + (n % 16 != 0);
  const int64_t cut = n % 16 ? n - 16 : n;  /* the places the full blocks keep */
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
  for (int64_t t = 0; t < B * parts; ++t) {
    const int64_t b = t / parts, k = t % parts;  /* replica, block (k == blocks: partial) */
    double z[16];
    normal_block(u + b * stride + (k < blocks ? 16 * k : n), z);
    const int64_t at = k < blocks ? 16 * k : n - 16;
    for (int j = 0; j < 16 && (k == blocks || at + j < cut); ++j) {
      if (out32) out32[b * n + at + j] = (float)z[j];
      else out64[b * n + at + j] = z[j];
    }
  }
}

/* kernels.table_pair_energies' sums over one table (K slots a column, Q columns; column c
   is particle rows[c], or c where rows is NULL): for each slot, e = (r / sigma - 1)^2 in
   float as torch computes it, r the distance to the slot's particle; out[0] += e of the
   slots of a real particle (index < P) within sigma (the core), out[1] += e of the
   other-ring slots with sigma < r <= l_adh (the adhesion). Summed in float over a
   column's slots, then in double over the columns. */
void pair_energies(const float* xs, const float* ys, const int32_t* pk, const int64_t* rows,
                   int64_t K, int64_t Q, int64_t P, float sigma, float l_adh,
                   int64_t threads, double* out) {
  const int64_t nvec = (Q + 7) / 8;
  double core = 0.0, adhesion = 0.0;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static) \
    reduction(+ : core, adhesion)
  for (int64_t v = 0; v < nvec; ++v) {
    const int64_t c = 8 * v;
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const __m256i valid = _mm256_cmpgt_epi32(_mm256_set1_epi32((int)(Q - c)), lane);
    const __m256 vf = _mm256_castsi256_ps(valid);
    __m256 px, py;
    if (rows) {
      int32_t own[8];
      for (int k = 0; k < 8; ++k) own[k] = c + k < Q ? (int32_t)rows[c + k] : 0;
      const __m256i r = _mm256_loadu_si256((const __m256i*)own);
      px = _mm256_i32gather_ps(xs, r, 4);
      py = _mm256_i32gather_ps(ys, r, 4);
    } else {
      px = _mm256_maskload_ps(xs + c, valid);
      py = _mm256_maskload_ps(ys + c, valid);
    }
    const __m256i mask = _mm256_set1_epi32(536870911), vP = _mm256_set1_epi32((int)P);
    const __m256 vs = _mm256_set1_ps(sigma), vl = _mm256_set1_ps(l_adh);
    const __m256 one = _mm256_set1_ps(1.0f);
    __m256 ec = _mm256_setzero_ps(), ea = ec;
    for (int64_t k = 0; k < K; ++k) {
      const __m256i p = _mm256_maskload_epi32(pk + k * Q + c, valid);
      const __m256i idx = _mm256_and_si256(p, mask);
      const __m256 other = _mm256_castsi256_ps(
          _mm256_cmpgt_epi32(_mm256_srai_epi32(p, 29), _mm256_setzero_si256()));
      const __m256 dx = _mm256_sub_ps(px, _mm256_i32gather_ps(xs, idx, 4));
      const __m256 dy = _mm256_sub_ps(py, _mm256_i32gather_ps(ys, idx, 4));
      const __m256 r = _mm256_sqrt_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)));
      const __m256 t = _mm256_sub_ps(_mm256_div_ps(r, vs), one);
      const __m256 e = _mm256_mul_ps(t, t);
      const __m256 real = _mm256_castsi256_ps(_mm256_cmpgt_epi32(vP, idx));
      const __m256 in_core = _mm256_and_ps(_mm256_and_ps(vf, real),
                                           _mm256_cmp_ps(r, vs, _CMP_LE_OQ));
      const __m256 in_adh = _mm256_and_ps(
          _mm256_and_ps(_mm256_and_ps(vf, other), _mm256_cmp_ps(r, vs, _CMP_GT_OQ)),
          _mm256_cmp_ps(r, vl, _CMP_LE_OQ));
      ec = _mm256_add_ps(ec, _mm256_and_ps(in_core, e));
      ea = _mm256_add_ps(ea, _mm256_and_ps(in_adh, e));
    }
    float lc[8], la[8];
    _mm256_storeu_ps(lc, ec);
    _mm256_storeu_ps(la, ea);
    for (int k = 0; k < 8; ++k) {
      core += lc[k];
      adhesion += la[k];
    }
  }
  out[0] += core;
  out[1] += adhesion;
}
"""

#: Compiler flags: AVX2 (no ``-march=native``, so that a cache folder shared by the
#: nodes of a cluster holds code every AVX2 node runs), no FMA contraction and no fast
#: math, so that the arithmetic is inductor's, operation by operation. ``-fno-math-errno``
#: changes no result (the C library's functions are the same; errno is never read): it
#: lets the compiler take sin and cos of one angle in one ``sincos`` call (the normals:
#: 134 -> 80 us for 10^4 at 2 threads) and a square root in one instruction.
FLAGS = ("-O3", "-mavx2", "-ffp-contract=off", "-fno-fast-math", "-fno-math-errno",
         "-fopenmp", "-shared", "-fPIC", "-std=c11")

#: Fingerprint (:func:`fingerprint`) of the torch code :data:`SOURCE` mirrors:
#: :func:`torchrings.kernels.pair_block`, one table's loop and the levels' add-back
#: (:func:`~torchrings.kernels.table_sums`, :func:`~torchrings.kernels.step_table_sums`),
#: the records' pair energies (:func:`~torchrings.kernels.table_pair_energies`),
#: :func:`torchrings.step_table.unpack_slots` with the slot codes and
#: :func:`~torchrings.step_table.overflow_columns`, and the table build's passes
#: (:func:`torchrings.step_table._candidates`, ``_count_pass``, ``_pop_lowest``,
#: ``_fill_pass``: the keep rule, the counts, the slot order; the cell sort and stencil
#: runs, :func:`torchrings.neighbors.cell_sort` and :func:`~torchrings.neighbors.stencil_runs`,
#: with the cells of :func:`~torchrings.neighbors.cell_ids` and their grid), and the forces
#: along the rings and the move (:func:`torchrings.kernels.ring_forces`,
#: :func:`~torchrings.kernels.ring_sum`, :func:`~torchrings.kernels.ring_planes`,
#: :func:`~torchrings.kernels.ring_constants`, :func:`torchrings.integrate.euler_update`).
#: A term added to ``pair_block`` or ``ring_forces`` changes it, and :func:`load` then
#: keeps the torch code (with a warning) until the C has the term too and this line the
#: new value: so a new term is never silently left out of the step.
MIRRORED = "9d12f052545222de:f1429b4c98f32258:957d881b870f4d4a:dca679b76020ccdf"

#: The float32 count pass: ``"runs"`` (one particle at a time, the candidates of each of
#: its stencil runs 8 a vector: contiguous loads, no gathers; ``benchmarks/RESULTS.md``,
#: issue 19, eleventh session), ``"avx2"`` (8 particles a vector, hardware gathers) or
#: ``"scalar"`` (the reference loop); tests compare them.
_count_form = "runs"

#: int64 slots of one particle's record of the ``"runs"`` count pass (one 64-byte cache
#: line): its 5 words, then its 5 runs' starts as int32 (the fill reads them together).
RECORD_WORDS = 8

#: Seconds allowed for the compiler (a hung compiler must not hang a run).
COMPILE_TIMEOUT = 120

_lib: ctypes.CDLL | None = None
_tried = False
#: Plain flags (``torch.compile`` guards them when it traces :func:`active`).
_loaded = False
_ring_loaded = False
_enabled = os.environ.get("TORCHRINGS_NATIVE", "1") != "0"


def cache_dir() -> Path:
    """Where the built kernel is kept: ``$TORCHRINGS_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/torchrings`` or ``~/.cache/torchrings``."""
    if os.environ.get("TORCHRINGS_CACHE_DIR"):
        return Path(os.environ["TORCHRINGS_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "torchrings"


def cpu_has_avx2() -> bool:
    """Whether this CPU runs the kernel (x86 with AVX2, as inductor detects it)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    from .compile_options import vector_isas

    return "avx2" in vector_isas()


def _build(folder: Path | None = None) -> ctypes.CDLL:
    """Compile :data:`SOURCE` into ``folder`` (default :func:`cache_dir`; a private
    temporary folder where that is not writable) once per source, flags and compiler
    version, atomically (the jobs of a multirun may race), and load it. Keep the cache
    folder private: whatever ``.so`` of the expected name it holds is loaded."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (set CC)")
    version = subprocess.run([cc, "--version"], capture_output=True, text=True,
                             timeout=COMPILE_TIMEOUT).stdout.split("\n")[0]
    key = hashlib.sha256("\0".join((SOURCE, cc, version, *FLAGS)).encode()).hexdigest()[:16]
    folder = cache_dir() if folder is None else folder
    target = folder / f"pair_sums_{key}.so"
    if not target.exists():
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp_parent = tempfile.mkdtemp(dir=folder)
        except OSError:  # not writable: build in a private temporary folder instead
            folder = Path(tempfile.mkdtemp(prefix="torchrings-native-"))
            target, tmp_parent = folder / target.name, tempfile.mkdtemp(dir=folder)
        try:
            src = Path(tmp_parent) / "pair_sums.c"
            src.write_text(SOURCE)
            out = Path(tmp_parent) / target.name
            done = subprocess.run([cc, *FLAGS, str(src), "-o", str(out)],
                                  capture_output=True, text=True, timeout=COMPILE_TIMEOUT)
            if done.returncode != 0:
                raise RuntimeError(f"{cc} failed: {done.stderr.strip()[:2000]}")
            os.replace(out, target)
        finally:
            shutil.rmtree(tmp_parent, ignore_errors=True)
    lib = ctypes.CDLL(str(target))
    f = ctypes.c_float
    lib.pair_sums.argtypes = ([ctypes.c_void_p] * 4 + [ctypes.c_int64] * 2 + [f] * 6
                              + [ctypes.c_int64, ctypes.c_void_p])
    lib.pair_sums.restype = None
    vp, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.step_pair_sums.argtypes = [vp] * 3 + [i64] * 3 + [vp] * 5 + [f] * 6 + [i64, vp, vp]
    lib.step_pair_sums.restype = None
    lib.ring_step.argtypes = [vp] * 7 + [i64] * 3 + [vp, i64, vp, vp, vp]
    lib.ring_step.restype = None
    lib.pair_energies.argtypes = [vp] * 4 + [i64] * 3 + [f] * 2 + [i64, vp]
    lib.pair_energies.restype = None
    lib.normals.argtypes = [vp] + [i64] * 4 + [vp, vp]
    lib.normals.restype = None
    lib.step_fused.argtypes = [vp, f, vp] + [i64] * 2 + [vp] * 10 + [i64] * 3 + \
        [vp, i64] + [vp] * 3
    lib.step_fused.restype = None
    for name, real in (("table_count_f32", ctypes.c_float), ("table_count_f64", ctypes.c_double),
                       ("table_count_avx2", ctypes.c_float),
                       ("table_count_runs", ctypes.c_float)):
        getattr(lib, name).argtypes = [vp] * 6 + [i64] * 2 + [real] * 2 + [i64, vp, vp]
        getattr(lib, name).restype = None
    lib.table_fill.argtypes = [vp] * 4 + [i64] * 3 + [vp, i64] + [vp] * 5 + [i64, vp]
    lib.table_fill.restype = None
    lib.table_fill_records.argtypes = [vp] * 2 + [i64] * 3 + [vp, i64] + [vp] * 5 + [i64, vp]
    lib.table_fill_records.restype = None
    for name in ("ring_contacts_f32", "ring_contacts_f64"):
        getattr(lib, name).argtypes = [vp] * 3 + [i64] * 2 + [ctypes.c_double] * 2 + \
            [i64] * 3 + [vp]
        getattr(lib, name).restype = i64
    lib.ring_components.argtypes = [vp, i64, i64, vp, vp]
    for name in ("cell_runs_f32", "cell_runs_f64"):
        getattr(lib, name).argtypes = [vp] * 2 + [i64] * 5 + [vp] * 7
        getattr(lib, name).restype = i64
    for real in ("f32", "f64"):
        getattr(lib, f"cell_bounds_{real}").argtypes = [vp, i64, i64, ctypes.c_double, i64,
                                                        vp, vp]
        getattr(lib, f"cell_bounds_{real}").restype = i64
        getattr(lib, f"cell_ids_{real}").argtypes = [vp, i64, i64, ctypes.c_double, vp] + \
            [i64] * 5 + [vp]
        getattr(lib, f"cell_ids_{real}").restype = None
    lib.ring_components.restype = None
    lib.overflow_columns.argtypes = [vp, i64, i64, i64, vp, vp]
    lib.overflow_columns.restype = i64
    lib.splice_main.argtypes = [vp, vp, i64, i64, i64, vp, i64, vp]
    lib.splice_main.restype = None
    lib.splice_level.argtypes = [vp, i64, vp, vp, i64, vp, i64, i64, vp, i64, i64, i64, vp,
                                 vp]
    lib.splice_level.restype = None
    return lib


def _tokens(fn: Callable) -> str:
    """``fn``'s source as tokens, without its docstring, comments and layout."""
    src = inspect.getsource(fn)
    doc = ast.get_docstring(ast.parse(src.lstrip()).body[0], clean=False)
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT,
            tokenize.DEDENT, tokenize.ENDMARKER}

    def is_doc(token: str) -> bool:  # an f-string (a STRING token before 3.12) is not
        try:
            return ast.literal_eval(token) == doc
        except ValueError:
            return False

    return " ".join(t.string for t in tokenize.generate_tokens(io.StringIO(src).readline)
                    if t.type not in skip and not (t.type == tokenize.STRING and doc
                                                   and is_doc(t.string)))


def fingerprint() -> str:
    """The fingerprint of the code the C loops mirror (see :data:`MIRRORED`): the pair
    loop and the slot layout, the table build's keep rule and slot order, then the
    forces along the rings."""
    from . import integrate, kernels
    from . import neighbors as nb
    from . import step_table as st

    def digest(*parts: object) -> str:
        text = " | ".join(_tokens(p) if callable(p) else repr(p) for p in parts)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    codes = (st.INDEX_BITS, st.CODE_SAME, st.CODE_TYPE2, st.CODE_TYPE1)
    return ":".join((digest(kernels.pair_block, kernels.table_sums, kernels.step_table_sums,
                            kernels.table_pair_energies),
                     digest(st.unpack_slots, st.overflow_columns, codes),
                     digest(st._candidates, st._count_pass, st._pop_lowest, st._fill_pass,
                            st.TAG_BIT, st.ROWS, nb.cell_sort, nb.stencil_runs, nb.cell_ids,
                            nb.cell_grid, nb.replica_tiles, nb.TILE_GAP,
                            nb.CELLS_PER_CUTOFF),
                     digest(kernels.ring_forces, kernels.ring_sum, kernels.ring_planes,
                            kernels.ring_constants, integrate.euler_update)))


def _self_check(now: str | None = None) -> str | None:
    """Why the loaded kernel may not be used, or None: the code it mirrors changed
    (``now``: its :func:`fingerprint`, read here unless given), or it disagrees with
    eager :func:`torchrings.kernels.pair_block` on a random table (both kinds of column,
    all three slot codes, close and far pairs and the sentinel)."""
    from .forces import coefficients
    from .kernels import native_constants, pair_block, step_constants
    from .params import ModelParams

    try:
        now = now or fingerprint()
    except (OSError, TypeError, SyntaxError) as err:  # no source to read
        return f"cannot read the torch pair loop's source ({err})"
    if now.split(":")[:3] != MIRRORED.split(":")[:3]:
        return (f"torchrings.kernels.pair_block, the slot codes or the table build's keep "
                f"rule changed (fingerprint {now}, the C mirrors {MIRRORED}): add the change "
                f"to native.SOURCE and set native.MIRRORED, or set TORCHRINGS_NATIVE=0")
    k = step_constants(coefficients(ModelParams(), 1, torch.device("cpu"), torch.float32))
    gen = torch.Generator().manual_seed(0)
    P, K = 45, 4
    xs = torch.cat([torch.rand(P, generator=gen) * 3.0, torch.tensor([1e6])])
    ys = torch.cat([torch.rand(P, generator=gen) * 3.0, torch.tensor([1e6])])
    idx = torch.randint(0, P + 1, (K, P), generator=gen, dtype=torch.int32)
    table = idx | (torch.randint(0, 3, (K, P), generator=gen, dtype=torch.int32) << 29)
    rows = torch.randint(0, P + 1, (P,), generator=gen)
    consts = native_constants(k)
    for r, px, py in ((None, xs[:P], ys[:P]), (rows, xs[rows], ys[rows])):
        got = pair_sums(xs, ys, table, r, consts)
        want = torch.stack(pair_block(xs, ys, px, py, table, k))
        err = float(((got - want).abs().amax(1) / want.abs().amax(1).clamp(min=1.0)).max())
        if not err <= 1e-5:
            return f"the C loop disagrees with pair_block on a test table (error {err:.2e})"
    return None


def _ring_check(now: str | None = None) -> str | None:
    """Why :func:`ring_step` may not be used, or None: the torch code it mirrors changed
    (the last part of :data:`MIRRORED`; ``now`` as for :func:`_self_check`), or it
    disagrees with
    :func:`torchrings.kernels.ring_forces` and :func:`torchrings.integrate.euler_update`
    on random rings of 3 and of 10, in 3 and 1 replicas (some particles past the wall,
    without contacts and with both kinds)."""
    from .forces import coefficients
    from .integrate import euler_update
    from .kernels import padded_planes, ring_constants, ring_forces, step_constants
    from .params import ModelParams

    try:
        now = now or fingerprint()
    except (OSError, TypeError, SyntaxError) as err:  # no source to read
        return f"cannot read the torch ring forces' source ({err})"
    if now.split(":")[3:] != MIRRORED.split(":")[3:]:
        return (f"torchrings.kernels.ring_forces or integrate.euler_update changed "
                f"(fingerprint {now}, the C mirrors {MIRRORED}): the step runs them in "
                f"torch; add the change to native.SOURCE (ring_step) and set "
                f"native.MIRRORED for the C's speed")
    k = step_constants(coefficients(ModelParams(), 1, torch.device("cpu"), torch.float32))
    gen = torch.Generator().manual_seed(1)
    for R, n, B in ((6, 3, 3), (3, 10, 1)):
        P = R * n
        x = (torch.rand(R, n, 2, generator=gen) - 0.5) * (2.2 * k.R0)  # some past R0
        xb, yb = padded_planes(x)
        sums = torch.rand(4, P, generator=gen)
        sums[2:] = torch.randint(0, 3, (2, P), generator=gen).sort(0).values.float()
        lam_rows, theta, v0 = (torch.rand(R, 3, generator=gen), torch.rand(R, generator=gen),
                               torch.rand(R, generator=gen))
        ref = x + torch.rand(R, n, 2, generator=gen)
        got = ring_step(xb, yb, sums, lam_rows, theta, v0, ref, B,
                        [*ring_constants(k), k.dt, k.mu])
        f = ring_forces(xb, yb, *(v.view(R, n) for v in sums), lam_rows, k)
        want = euler_update(x[..., 0], x[..., 1], *f, theta, v0, ref, k, B)
        err = max(float((g - w).abs().max() / w.abs().max().clamp(min=1.0))
                  for g, w in zip(got, want, strict=True))
        if not err <= 1e-5:
            return f"the C ring step disagrees with the torch one (error {err:.2e})"
    return None


def load() -> bool:
    """Build and load the kernel if this CPU can run it (once per process); whether it is
    loaded. A failed build is logged once and the step keeps inductor's loop."""
    global _lib, _tried, _loaded, _ring_loaded
    if not _tried and _enabled:
        _tried = True
        if cpu_has_avx2():
            try:
                _lib = _build()
            except (OSError, RuntimeError, subprocess.SubprocessError) as err:
                log.warning("native pair loop not built (%s); using the torch one", err)
            try:  # read the mirrored source once for both checks (tens of ms)
                now = fingerprint()
            except (OSError, TypeError, SyntaxError):
                now = None  # each check then says why
            why = None if _lib is None else _self_check(now)
            if why is not None:
                log.warning("native pair loop not used: %s", why)
            _loaded = _lib is not None and why is None
            ring_why = _ring_check(now) if _loaded else None
            if ring_why is not None:
                log.warning("native ring step not used: %s", ring_why)
            _ring_loaded = _loaded and ring_why is None
    return _loaded


def active(x: torch.Tensor) -> bool:
    """Whether the step's pair loop on tensors like ``x`` runs :func:`pair_sums`: loaded
    (:func:`load`), enabled, float32, CPU. Read while ``torch.compile`` traces the step,
    so a change recompiles it (dynamo guards the flags)."""
    return _enabled and _loaded and x.dtype == torch.float32 and x.device.type == "cpu"


def ring_active(x: torch.Tensor) -> bool:
    """Whether the step after the pair sums on tensors like ``x`` runs :func:`ring_step`:
    :func:`active`, and the ring code it mirrors unchanged (:func:`load` checks it).
    Read while ``torch.compile`` traces the step, as :func:`active` is."""
    return active(x) and _ring_loaded


def pair_loop_name(x: torch.Tensor) -> str:
    """Which pair loop the step runs on tensors like ``x``: ``"native"`` (this module's)
    or ``"torch"`` (inductor's when compiled, eager torch's else); for logs and
    benchmark records."""
    return "native" if active(x) else "torch"


@contextmanager
def disabled() -> Iterator[None]:
    """Run the torch pair loop inside the block (tests, A/B benchmarks)."""
    global _enabled
    old, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = old


def _kernel(op: str) -> ctypes.CDLL:
    """The loaded kernel, or a clear error naming ``op`` when it is not loaded."""
    if _lib is None:
        raise RuntimeError(f"torchrings.native.{op}: the kernel is not loaded (load())")
    return _lib


def _checked(op: str, xs: torch.Tensor, ys: torch.Tensor, table: torch.Tensor,
             table_name: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``xs, ys, table`` made contiguous, after checking that the kernel is loaded and
    that they are the CPU float32 planes and int32 slots the C reads."""
    _kernel(op)
    for name, t, dtype in (("xs", xs, torch.float32), ("ys", ys, torch.float32),
                           (table_name, table, torch.int32)):
        if t.dtype != dtype or t.device.type != "cpu":
            raise TypeError(f"{op}: {name} must be a CPU {dtype} tensor, got "
                            f"{t.dtype} on {t.device}")
    return xs.contiguous(), ys.contiguous(), table.contiguous()


def _array(ctype: type, values: list) -> ctypes.Array:
    """A C array of ``values`` (one zero element when empty) for a pointer argument."""
    return (ctype * max(1, len(values)))(*values)


#: The op's namespace: the package's name, so that a second copy of the package imported
#: under another name (the A/B scripts' "before" tree) registers its own op.
OP_NAMESPACE = __name__.split(".")[0]


@torch.library.custom_op(f"{OP_NAMESPACE}::pair_sums", mutates_args=())
def pair_sums(xs: torch.Tensor, ys: torch.Tensor, table: torch.Tensor,
              rows: torch.Tensor | None, constants: list[float]) -> torch.Tensor:
    """:func:`torchrings.kernels.pair_block` over one table, in C: ``(4, Q)`` rows
    ``fx, fy, n1, n_all`` for the ``(K, Q)`` packed slots ``table``.

    ``xs, ys``: float32 coordinate planes, the sentinel at index ``P``; ``rows``:
    ``(Q,)`` int64 particle of each column (the overflow levels), or None for the main
    table (column ``c`` is particle ``c``); ``constants``: ``eps_c, eps_adh, 1/sigma,
    sigma^2, l_adh^2, l_Lambda^2``.
    """
    xs, ys, table = _checked("pair_sums", xs, ys, table, "table")
    K, Q = table.shape
    if rows is not None:
        if rows.shape != (Q,) or rows.dtype != torch.int64:
            raise ValueError(f"pair_sums: rows must be ({Q},) int64, got "
                             f"{tuple(rows.shape)} {rows.dtype}")
        rows = rows.contiguous()
    out = torch.empty(4, Q, dtype=torch.float32)
    _lib.pair_sums(xs.data_ptr(), ys.data_ptr(), table.data_ptr(),
                   None if rows is None else rows.data_ptr(), K, Q, *constants,
                   torch.get_num_threads(), out.data_ptr())
    return out


@pair_sums.register_fake
def _pair_sums_fake(xs: torch.Tensor, ys: torch.Tensor, table: torch.Tensor,
                    rows: torch.Tensor | None, constants: list[float]) -> torch.Tensor:
    return xs.new_empty(4, table.shape[1])


def _levels(op: str, tables: list[torch.Tensor], rows: list[torch.Tensor],
            slots: list[torch.Tensor], P: int
            ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
    """The overflow levels of a step table of ``P`` particles, checked (int32 ``(K, Q)``
    tables, int64 ``(Q,)`` rows and ``(P,)`` slots, one of each per level) and
    contiguous, for :func:`step_pair_sums` and :func:`step_fused`."""
    if not len(tables) == len(rows) == len(slots):
        raise ValueError(f"{op}: one table, rows and slot per level")
    tables = [t.contiguous() for t in tables]
    rows = [r.contiguous() for r in rows]
    slots = [sl.contiguous() for sl in slots]
    for t, r, sl in zip(tables, rows, slots, strict=True):
        _ptr(t, torch.int32, "table", op)
        _ptr(r, torch.int64, "rows", op)
        _ptr(sl, torch.int64, "slot", op)
        if r.shape != (t.shape[1],) or sl.shape != (P,):
            raise ValueError(f"{op}: rows must be (Q,) and slot (P,)")
    return tables, rows, slots


@torch.library.custom_op(f"{OP_NAMESPACE}::step_pair_sums", mutates_args=())
def step_pair_sums(xs: torch.Tensor, ys: torch.Tensor, main: torch.Tensor,
                   tables: list[torch.Tensor], rows: list[torch.Tensor],
                   slots: list[torch.Tensor], constants: list[float]) -> torch.Tensor:
    """The pair sums ``(4, P)`` of a whole step table: :func:`pair_sums` of the main part
    ``(K0, P)`` plus each overflow level's (``tables[l]`` ``(K, Q)``, its columns'
    particles ``rows[l]``), added back through ``slots[l]`` ``(P,)`` as
    :func:`torchrings.kernels.step_force_planes` adds them, in one call (bit for bit
    the same)."""
    xs, ys, main = _checked("step_pair_sums", xs, ys, main, "main")
    K0, P = main.shape
    tables, rows, slots = _levels("step_pair_sums", tables, rows, slots, P)
    out = torch.empty(4, P, dtype=torch.float32)
    scratch = torch.empty(4 * max([t.shape[1] for t in tables], default=1),
                          dtype=torch.float32)

    i64, vp = ctypes.c_int64, ctypes.c_void_p
    _lib.step_pair_sums(xs.data_ptr(), ys.data_ptr(), main.data_ptr(), K0, P, len(tables),
                        _array(vp, [t.data_ptr() for t in tables]),
                        _array(i64, [t.shape[0] for t in tables]),
                        _array(i64, [t.shape[1] for t in tables]),
                        _array(vp, [r.data_ptr() for r in rows]),
                        _array(vp, [sl.data_ptr() for sl in slots]), *constants,
                        torch.get_num_threads(), out.data_ptr(), scratch.data_ptr())
    return out


@step_pair_sums.register_fake
def _step_pair_sums_fake(xs: torch.Tensor, ys: torch.Tensor, main: torch.Tensor,
                         tables: list[torch.Tensor], rows: list[torch.Tensor],
                         slots: list[torch.Tensor], constants: list[float]) -> torch.Tensor:
    return xs.new_empty(4, main.shape[1])


@torch.library.custom_op(f"{OP_NAMESPACE}::ring_step", mutates_args=())
def ring_step(xb: torch.Tensor, yb: torch.Tensor, sums: torch.Tensor,
              lam_rows: torch.Tensor, theta: torch.Tensor, v0: torch.Tensor,
              reference: torch.Tensor, replicas: int, constants: list[float]
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The step after the pair sums, in C: :func:`torchrings.kernels.ring_forces` and
    :func:`torchrings.integrate.euler_update`, bit for bit the compiled torch code's.
    Returns the new positions ``(R, n, 2)`` and each replica's largest squared
    displacement from ``reference`` ``(replicas,)``.

    ``xb, yb``: the padded float32 planes ``(P + 2 n + 1,)`` of
    :func:`torchrings.kernels.padded_planes`; ``sums``: ``(4, P)``
    (:func:`step_pair_sums`); ``lam_rows`` ``(R, 3)``, ``theta`` and ``v0`` ``(R,)``: each
    ring's tension row, polarity and speed; ``reference``: ``(R, n, 2)`` the positions of
    the last list build; ``constants``: :func:`torchrings.kernels.ring_constants`, then
    ``dt, mu``.
    """
    args = _ring_inputs("ring_step", xb, yb, sums, lam_rows, theta, v0, reference,
                        replicas, constants)
    R, n, _ = reference.shape
    threads = torch.get_num_threads()
    x_new = torch.empty(R, n, 2, dtype=torch.float32)
    d2 = torch.empty(replicas, dtype=torch.float32)
    scratch = torch.empty(3 * R + threads * replicas, dtype=torch.float32)
    ptrs = [t.data_ptr() for t in args]
    ptrs[0] += 4 * n  # particle 0 of the padded planes
    ptrs[1] += 4 * n
    _lib.ring_step(*ptrs, R, n, replicas, _array(ctypes.c_float, constants), threads,
                   scratch.data_ptr(), x_new.data_ptr(), d2.data_ptr())
    return x_new, d2


@ring_step.register_fake
def _ring_step_fake(xb: torch.Tensor, yb: torch.Tensor, sums: torch.Tensor,
                    lam_rows: torch.Tensor, theta: torch.Tensor, v0: torch.Tensor,
                    reference: torch.Tensor, replicas: int, constants: list[float]
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    return reference.new_empty(reference.shape), reference.new_empty(replicas)


def _ring_inputs(op: str, *tensors: torch.Tensor | int | list[float]
                 ) -> list[torch.Tensor]:
    """The checked, contiguous inputs of :func:`ring_step` (``xb, yb, sums, lam_rows,
    theta, v0, reference, replicas, constants``) or :func:`step_fused` (``x, lam_rows,
    theta, v0, reference, replicas, constants``), the tensors in that order."""
    _kernel(op)
    *given, replicas, constants = tensors
    reference = given[-1]
    R, n, _ = reference.shape
    P = R * n
    if R < 1 or n < 2 or replicas < 1 or R % replicas:
        raise ValueError(f"{op}: rings of n = {n} >= 2, in replicas = {replicas} "
                         f"equal blocks of the R = {R} >= 1 rings")
    head = ((("xb", (P + 2 * n + 1,)), ("yb", (P + 2 * n + 1,)), ("sums", (4, P)))
            if len(given) == 7 else (("x", (R, n, 2)),))
    names = (*head, ("lam_rows", (R, 3)), ("theta", (R,)), ("v0", (R,)),
             ("reference", (R, n, 2)))
    for (name, shape), t in zip(names, given, strict=True):
        if t.dtype != torch.float32 or t.device.type != "cpu" or tuple(t.shape) != shape:
            raise ValueError(f"{op}: {name} must be a CPU float32 tensor of shape "
                             f"{shape}, got {t.dtype} {tuple(t.shape)} on {t.device}")
    if len(constants) != 10:
        raise ValueError(f"{op}: 10 constants (kernels.ring_constants, dt, mu), got "
                         f"{len(constants)}")
    return [t.contiguous() for t in given]


def step_fused_eager(x: torch.Tensor, main: torch.Tensor, tables: list[torch.Tensor],
                     rows: list[torch.Tensor], slots: list[torch.Tensor],
                     pair_constants: list[float], lam_rows: torch.Tensor,
                     theta: torch.Tensor, v0: torch.Tensor, reference: torch.Tensor,
                     replicas: int, constants: list[float]
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole step but the polarity, in C, from the positions ``x`` ``(R, n, 2)``:
    their :func:`torchrings.kernels.padded_planes`, then :func:`step_pair_sums` and
    :func:`ring_step` in one pass over the particles (the sums of 8 particles go straight
    into their forces and move, never to memory). The same new positions ``(R, n, 2)``
    and replica maxima ``(replicas,)`` as those two, bit for bit.

    ``main``, ``tables``, ``rows``, ``slots``: the step table (as :func:`step_pair_sums`);
    ``pair_constants``: :func:`torchrings.kernels.native_constants`; the rest as
    :func:`ring_step`.

    :func:`step_fused` is this function as a ``torch.library`` custom op, for compiled
    graphs; called directly (eager) it skips the dispatcher's wrappers, about 90 us a
    call on the development host (``benchmarks/RESULTS.md``, issue 19, fifteenth
    session).
    """
    from .forces import SENTINEL_COORD

    R, n, _ = reference.shape
    P = R * n
    x, lam_rows, theta, v0, reference = _ring_inputs(
        "step_fused", x, lam_rows, theta, v0, reference, replicas, constants)
    if main.dtype != torch.int32 or main.dim() != 2 or main.shape[1] != P:
        raise ValueError(f"step_fused: main must be a ({P} columns) int32 table, got "
                         f"{main.dtype} {tuple(main.shape)}")
    main = main.contiguous()
    tables, rows, slots = _levels("step_fused", tables, rows, slots, P)
    threads = torch.get_num_threads()
    x_new = torch.empty(R, n, 2, dtype=torch.float32)
    d2 = torch.empty(replicas, dtype=torch.float32)
    scratch = torch.empty(2 * (P + 2 * n + 1) + 4 * sum(t.shape[1] for t in tables)
                          + 3 * R + threads * replicas, dtype=torch.float32)
    i64, vp, f = ctypes.c_int64, ctypes.c_void_p, ctypes.c_float
    _lib.step_fused(x.data_ptr(), SENTINEL_COORD, main.data_ptr(),
                    main.shape[0], len(tables), _array(vp, [t.data_ptr() for t in tables]),
                    _array(i64, [t.shape[0] for t in tables]),
                    _array(i64, [t.shape[1] for t in tables]),
                    _array(vp, [r.data_ptr() for r in rows]),
                    _array(vp, [sl.data_ptr() for sl in slots]), _array(f, pair_constants),
                    lam_rows.data_ptr(), theta.data_ptr(), v0.data_ptr(),
                    reference.data_ptr(), R, n, replicas, _array(f, constants), threads,
                    scratch.data_ptr(), x_new.data_ptr(), d2.data_ptr())
    return x_new, d2


step_fused = torch.library.custom_op(f"{OP_NAMESPACE}::step_fused",
                                     mutates_args=())(step_fused_eager)


@step_fused.register_fake
def _step_fused_fake(x: torch.Tensor, main: torch.Tensor, tables: list[torch.Tensor],
                     rows: list[torch.Tensor], slots: list[torch.Tensor],
                     pair_constants: list[float], lam_rows: torch.Tensor,
                     theta: torch.Tensor, v0: torch.Tensor, reference: torch.Tensor,
                     replicas: int, constants: list[float]
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    return reference.new_empty(reference.shape), reference.new_empty(replicas)


def normals_active(device: torch.device) -> bool:
    """Whether :func:`normals` may replace ``torch.randn`` on ``device``: the kernel
    loaded and enabled, the CPU."""
    return _enabled and _loaded and device.type == "cpu"


def normals_stride(n: int) -> int:
    """The uniforms ``torch.randn`` draws from a generator for ``n >= 16`` normals: ``n``,
    and 16 more when ``n`` is not a multiple of 16 (ATen's ``normal_fill`` redraws a
    partial last block of 16)."""
    return n + (16 if n % 16 else 0)


def normals(generators: Sequence[torch.Generator], n: int, dtype: torch.dtype,
            steps: int = 1) -> torch.Tensor:
    """``torch.cat([torch.randn(n, generator=g, dtype=torch.float64) for g in
    generators]).to(dtype)``, bit for bit and leaving each generator where ``randn``
    leaves it, with the Box-Muller transform of ATen's CPU ``normal_fill`` in C over the
    threads (torch's runs it on one thread, in scalar code: about 5 times its uniform
    draws). ``n < 16`` (another algorithm in torch) draws with ``torch.randn``.

    ``steps > 1``: that many such draws, one after the other, as ``(steps, B n)``: each
    generator's uniforms of all of them in one call (``randn``'s uniforms are drawn one
    after the other, so they are the same numbers), which saves a call per generator per
    draw (:class:`torchrings.noise.RingNoise` draws the noise of several steps ahead)."""
    if steps < 1:
        raise ValueError(f"normals: steps = {steps} is invalid: allowed range is >= 1")
    if n < 16:
        xi = torch.stack([torch.cat([torch.randn(n, generator=g, dtype=torch.float64)
                                     for g in generators]) for _ in range(steps)])
        return (xi[0] if steps == 1 else xi).to(dtype)
    _kernel("normals")
    wide = dtype == torch.float64
    if not wide and dtype != torch.float32:
        raise ValueError(f"normals: dtype must be float32 or float64, got {dtype}")
    stride = normals_stride(n)
    B = len(generators)
    u = torch.empty(B, steps * stride, dtype=torch.float64)
    for row, g in zip(u, generators, strict=True):  # torch.rand's draws, in place
        row.uniform_(generator=g)
    out = torch.empty(B * steps * n, dtype=dtype)  # (B, steps, n): each row's normals
    _lib.normals(u.data_ptr(), B * steps, n, stride, torch.get_num_threads(),
                 None if wide else out.data_ptr(), out.data_ptr() if wide else None)
    if steps == 1:
        return out
    return out.view(B, steps, n).transpose(0, 1).reshape(steps, B * n)


@torch.library.custom_op(f"{OP_NAMESPACE}::table_pair_energies", mutates_args=())
def table_pair_energies(xs: torch.Tensor, ys: torch.Tensor, tables: list[torch.Tensor],
                        rows: list[torch.Tensor | None], sigma: float, l_adh: float
                        ) -> torch.Tensor:
    """The sums of :func:`torchrings.kernels.table_pair_energies` in C, float64 ``(2,)``:
    ``(r/sigma - 1)^2`` over the core slots and over the adhesion slots of the step
    table's parts ``tables`` (the main part with ``rows`` None, then each level with its
    columns' particles), each pair seen from both of its particles. ``xs, ys``: the
    float32 coordinate planes, the sentinel at ``P``. Equal to the torch sums to
    float32 rounding (another order of summation, in double over the columns)."""
    _kernel("table_pair_energies")
    P = xs.shape[0] - 1
    out = torch.zeros(2, dtype=torch.float64)
    for table, r in zip(tables, rows, strict=True):
        xs, ys, table = _checked("table_pair_energies", xs, ys, table, "table")
        K, Q = table.shape
        if r is not None:
            r = r.contiguous()
            _ptr(r, torch.int64, "rows", "table_pair_energies")
            if r.shape != (Q,):
                raise ValueError(f"table_pair_energies: rows must be ({Q},), got "
                                 f"{tuple(r.shape)}")
        _lib.pair_energies(xs.data_ptr(), ys.data_ptr(), table.data_ptr(),
                           None if r is None else r.data_ptr(), K, Q, P, sigma, l_adh,
                           torch.get_num_threads(), out.data_ptr())
    return out


@table_pair_energies.register_fake
def _table_pair_energies_fake(xs: torch.Tensor, ys: torch.Tensor, tables: list[torch.Tensor],
                              rows: list[torch.Tensor | None], sigma: float, l_adh: float
                              ) -> torch.Tensor:
    return xs.new_empty(2, dtype=torch.float64)


# ---------------------------------------------------------------------- the table build
def build_active(x: torch.Tensor) -> bool:
    """Whether the compiled step table's build on coordinates like ``x`` runs
    :func:`table_count` and :func:`table_fill`: loaded, enabled, CPU, float32 or
    float64 (integer results: the same table as the torch passes, bit for bit)."""
    return (_enabled and _loaded and x.device.type == "cpu"
            and x.dtype in (torch.float32, torch.float64))


def index_active(t: torch.Tensor) -> bool:
    """Whether the table's integer passes on tensors like ``t`` (:func:`overflow_columns`,
    the per-replica splice) run in C: loaded, enabled, CPU (the same integers as the
    torch code)."""
    return _enabled and _loaded and t.device.type == "cpu"


def _ptr(t: torch.Tensor, dtype: torch.dtype, name: str, op: str = "native table build"
         ) -> int:
    """``t``'s data pointer, after checking what the C reads it as."""
    if t.dtype != dtype or t.device.type != "cpu" or not t.is_contiguous():
        raise TypeError(f"{op}: {name} must be a contiguous CPU {dtype} "
                        f"tensor, got {t.dtype} on {t.device}"
                        f"{'' if t.is_contiguous() else ', not contiguous'}")
    return t.data_ptr()


#: Buffers of at least this many bytes are kept for reuse by :func:`_buffer`.
POOL_MIN_BYTES = 1 << 22
#: Free buffers kept (a build takes about 10; the oldest beyond these are dropped).
POOL_SIZE = 12
#: Alignment (bytes) of a kept buffer's first element, as torch's CPU allocator gives.
POOL_ALIGN = 64

_pool_lock = threading.Lock()
_pool_free: list[np.ndarray] = []
#: Blocks given back since the last lease (a finalizer may run anywhere, even inside
#: the lock's block during a garbage collection, so it only appends here).
_pool_returned: collections.deque[np.ndarray] = collections.deque()


def _give_back(block: np.ndarray) -> None:
    """A leased block's last holder is gone: keep it for the next lease."""
    _pool_returned.append(block)


def _buffer(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """``torch.empty(shape, dtype=dtype)``; a large one is made in a kept block of memory
    that nothing holds any more, where there is one. At 10^6 particles a fresh table's
    pages cost more to fault in than the C pass costs to fill them (``benchmarks/
    RESULTS.md``, issue 19, twelfth session), so the build's arrays reuse the memory of
    the arrays of earlier builds that have been dropped.

    A block is lent through a NumPy view of it (:func:`torch.frombuffer`): the tensor's
    storage holds that view until the storage itself is freed, that is until no
    tensor, view, storage object, NumPy array or autograd record refers to it any more.
    Only then does the block return to the pool (a finalizer on the view), so memory in
    use is never handed out twice. A storage moved to shared memory no longer uses it."""
    size = torch.Size(shape)
    nbytes = size.numel() * dtype.itemsize
    if nbytes < POOL_MIN_BYTES:
        return torch.empty(size, dtype=dtype)
    block = None
    with _pool_lock:
        while _pool_returned:
            _pool_free.append(_pool_returned.popleft())
        del _pool_free[:-POOL_SIZE]
        for k in range(len(_pool_free) - 1, -1, -1):  # the most recently freed first
            if _pool_free[k].nbytes == nbytes + POOL_ALIGN:
                block = _pool_free.pop(k)
                break
    if block is None:
        block = np.empty(nbytes + POOL_ALIGN, dtype=np.uint8)
    offset = -block.ctypes.data % POOL_ALIGN
    lease = block[offset:offset + nbytes]
    weakref.finalize(lease, _give_back, block).atexit = False  # nothing to keep at exit
    return torch.frombuffer(lease, dtype=dtype).view(size)


def release_buffers() -> None:
    """Drop the kept free blocks of :func:`_buffer` (blocks in use are dropped when their
    tensors are)."""
    with _pool_lock:
        _pool_returned.clear()
        _pool_free.clear()


def cell_ids(points: torch.Tensor, radius: float, replicas: int = 1
             ) -> tuple[torch.Tensor, int, int]:
    """:func:`torchrings.neighbors.cell_ids` of ``(P, 2)`` contiguous float32 or float64
    CPU points in C: the same ids and grid, and the same errors (a particle far away,
    points not finite). Two passes (each block's least coordinates and the grid's
    extent, then the ids) where torch makes about eight; the floors are taken of the
    same rounded quotients as torch's (``-ffp-contract=off``)."""
    from .neighbors import CELLS_PER_CUTOFF, cell_grid, check_finite

    lib = _kernel("cell_ids")
    P, B = points.shape[0], int(replicas)
    if (points.dtype not in (torch.float32, torch.float64) or points.shape != (P, 2)
            or points.device.type != "cpu" or B < 1 or P % B):
        raise TypeError(f"native cell_ids: points must be (P, 2) float32 or float64 on the "
                        f"CPU in {B} equal blocks, got {tuple(points.shape)} {points.dtype} "
                        f"on {points.device}")
    points = points.detach().contiguous()
    cell = float(radius) / CELLS_PER_CUTOFF
    suffix = "f32" if points.dtype == torch.float32 else "f64"
    lo = torch.empty((B, 2), dtype=points.dtype)
    top = (ctypes.c_double * 2)()
    threads = torch.get_num_threads()
    if getattr(lib, f"cell_bounds_{suffix}")(points.data_ptr(), P, B, cell, threads,
                                              lo.data_ptr(), top):
        check_finite(points)  # raises
    ncx, ncy, tile_w, tile_h, cols = cell_grid(list(top), cell, B, points)
    cid = _buffer((P,), torch.int32)
    getattr(lib, f"cell_ids_{suffix}")(points.data_ptr(), P, B, cell, lo.data_ptr(), ncx,
                                       tile_w, tile_h, cols, threads, cid.data_ptr())
    return cid, ncx, ncy


def cell_runs(points: torch.Tensor, radius: float, replicas: int = 1
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`torchrings.neighbors.cell_runs` of ``(P, 2)`` float32 or float64 CPU points
    (``replicas`` equal blocks, each gridded alone),
    with the sort (a stable counting sort by cell) and the stencil runs in C:
    ``(order, sx, sy, start, length)``, the same integers and coordinates. The cells are
    :func:`torchrings.neighbors.cell_ids`' (:func:`cell_ids`: the same ids, in C)."""
    from .neighbors import CELLS_PER_CUTOFF

    lib = _kernel("cell_runs")
    P = points.shape[0]
    pts = points.detach().contiguous()
    cid, ncx, ncy = cell_ids(pts, radius, replicas)  # checks the points
    rows = 2 * CELLS_PER_CUTOFF + 1
    order = _buffer((P,), torch.int32)
    sx, sy = _buffer((P,), pts.dtype), _buffer((P,), pts.dtype)
    start = _buffer((rows, P), torch.int32)
    length = _buffer((rows, P), torch.int32)
    starts = torch.empty(ncx * ncy, dtype=torch.int32)
    ends = torch.empty(ncx * ncy, dtype=torch.int32)
    kernel = lib.cell_runs_f32 if pts.dtype == torch.float32 else lib.cell_runs_f64
    done = kernel(pts.data_ptr(), cid.data_ptr(), P, ncx, ncy, CELLS_PER_CUTOFF,
                  torch.get_num_threads(), order.data_ptr(), sx.data_ptr(), sy.data_ptr(),
                  start.data_ptr(), length.data_ptr(), starts.data_ptr(), ends.data_ptr())
    if done < 0:
        raise MemoryError("native cell_runs: out of memory")
    return order, sx, sy, start, length


def table_count(sx: torch.Tensor, sy: torch.Tensor, tagged: torch.Tensor,
                first: torch.Tensor, start: torch.Tensor, length: torch.Tensor, n: int,
                cut2: float, same2: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(words, counts)`` of :func:`torchrings.step_table._count_pass` (the keep bits of
    each particle's stencil runs and the neighbours of each particle in original order,
    ``(P,)`` int64), in C. ``words`` is ``(ROWS, P)`` int64, or, from the float32
    ``"runs"`` form, ``(P, RECORD_WORDS)`` records (each particle's words, then its runs'
    starts; :func:`plain_words` gives the ``(ROWS, P)`` view), which :func:`table_fill`
    reads one cache line per particle."""
    P = sx.shape[0]
    if sx.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"native table build: sx must be float32 or float64, got {sx.dtype}")
    if start.shape != (5, P) or length.shape != (5, P):
        raise ValueError(f"native table build: start and length must be (5, {P})")
    if P and int(length.max()) > 62:
        raise ValueError("native table build: a run longer than 62 candidates (one word)")
    records = sx.dtype == torch.float32 and _count_form == "runs"
    if records:  # one cache line per particle: its words, then its runs' starts
        words = _buffer((P, RECORD_WORDS), torch.int64)
    else:
        words = _buffer(tuple(start.shape), torch.int64)
    counts = _buffer((P,), torch.int64)
    kernel = {"runs": _lib.table_count_runs, "avx2": _lib.table_count_avx2,
              "scalar": _lib.table_count_f32}[_count_form] \
        if sx.dtype == torch.float32 else _lib.table_count_f64
    i32 = torch.int32
    kernel(_ptr(sx, sx.dtype, "sx"), _ptr(sy, sx.dtype, "sy"), _ptr(tagged, i32, "tagged"),
           _ptr(first, i32, "first"), _ptr(start, i32, "start"),
           _ptr(length, i32, "length"), P, n, cut2, same2, torch.get_num_threads(),
           words.data_ptr(), counts.data_ptr())
    return words, counts


def plain_words(words: torch.Tensor, P: int) -> torch.Tensor:
    """:func:`table_count`'s words of ``P`` particles as ``(ROWS, P)`` (a view of its
    records, if it wrote records), for comparisons with
    :func:`torchrings.step_table._count_pass`."""
    return words[:, :5].t() if words.shape == (P, RECORD_WORDS) else words


def table_fill(words: torch.Tensor, start: torch.Tensor, tagged: torch.Tensor,
               first: torch.Tensor, n: int, K0: int,
               levels: list[tuple[int, int, int, torch.Tensor]]
               ) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The main table ``(K0, P)`` and each overflow level's table ``(K, Q)`` from
    :func:`table_count`'s words, as :func:`torchrings.step_table._main_rows` and
    :func:`~torchrings.step_table._fill_pass` fill them. ``levels``: ``(first_slot, K, Q,
    slot)`` per level, ``slot`` the ``(P,)`` int64 column of each particle (``Q`` =
    none), as :func:`torchrings.step_table.overflow_columns` gives it.

    ``words`` is ``(ROWS, P)`` (then ``start`` holds the runs' starts), or
    ``(P, RECORD_WORDS)`` records from :func:`table_count` (they hold the starts, and
    each particle's ring start is taken as ``i - i % n``, which is the ``first`` that
    :func:`torchrings.step_table.compiled_step_pairs` passes; ``first`` is not read)."""
    P = tagged.shape[0]
    records = words.shape == (P, RECORD_WORDS)  # never (5, P): that would need P = 5 = 8
    if not records and words.shape != (5, P):
        raise ValueError(f"native table build: words must be (5, {P}) or "
                         f"({P}, {RECORD_WORDS}) records, got {tuple(words.shape)}")
    main = _buffer((K0, P), torch.int32)  # every slot written by the C
    inverse = _buffer((P,), torch.int32)
    tables = [torch.full((K, Q), P, dtype=torch.int32) for _, K, Q, _ in levels]
    slots = [slot.contiguous() for *_, slot in levels]
    for slot in slots:
        _ptr(slot, torch.int64, "slot")
        if slot.shape != (P,):
            raise ValueError(f"native table build: slot must be ({P},)")

    i64 = ctypes.c_int64
    i32 = torch.int32
    level_args = (main.data_ptr(), len(levels), _array(i64, [lv[0] for lv in levels]),
                  _array(i64, [lv[1] for lv in levels]), _array(i64, [lv[2] for lv in levels]),
                  _array(ctypes.c_void_p, [t.data_ptr() for t in tables]),
                  _array(ctypes.c_void_p, [s.data_ptr() for s in slots]),
                  torch.get_num_threads(), inverse.data_ptr())
    if records:  # the starts are in the records (start is not read)
        _lib.table_fill_records(_ptr(words, torch.int64, "words"), _ptr(tagged, i32, "tagged"),
                                P, n, K0, *level_args)
    else:
        _lib.table_fill(_ptr(words, torch.int64, "words"), _ptr(start, i32, "start"),
                        _ptr(tagged, i32, "tagged"), _ptr(first, i32, "first"), P, n, K0,
                        *level_args)
    return main, tables


def overflow_columns(counts: torch.Tensor, start: int, Q: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`torchrings.step_table.overflow_columns` in C (one pass over the counts)."""
    P = counts.shape[0]
    rows = torch.empty(Q, dtype=torch.int64)
    slot = _buffer((P,), torch.int64)
    q = _kernel("overflow_columns").overflow_columns(
        _ptr(counts, torch.int64, "counts", "overflow columns"), P, int(start), int(Q),
        rows.data_ptr(), slot.data_ptr())
    if q < 0:
        raise ValueError(f"overflow columns: more than Q = {Q} particles have more than "
                         f"{start} neighbours")
    return rows, slot


def _owners(replicas: torch.Tensor, B: int) -> torch.Tensor:
    owner = torch.full((B,), -1, dtype=torch.int64)
    owner[replicas.cpu()] = torch.arange(replicas.shape[0])
    return owner


def splice_main(old: torch.Tensor, part: torch.Tensor, replicas: torch.Tensor,
                in_place: bool = False) -> torch.Tensor:
    """The main table of :func:`torchrings.step_table.splice_replicas`, in C: the
    columns of ``replicas`` (ascending) from ``part``, shifted, the others from ``old``.
    ``in_place``: written into ``old`` (only the columns of ``replicas`` are touched),
    which is returned."""
    K0, P = old.shape
    m = part.shape[1] // replicas.shape[0]
    if part.shape[0] != K0:
        raise ValueError(f"splice: the part's main table has {part.shape[0]} rows, not {K0}")
    out = old if in_place else _buffer((K0, P), torch.int32)
    owner = _owners(replicas, P // m)
    i32 = torch.int32
    _kernel("splice_main").splice_main(_ptr(old, i32, "old", "splice"),
                                       _ptr(part, i32, "part", "splice"), K0, P, m,
                                       owner.data_ptr(), torch.get_num_threads(),
                                       out.data_ptr())
    return out


def splice_level(old: torch.Tensor, old_slot: torch.Tensor, part: torch.Tensor,
                 part_slot: torch.Tensor, rows: torch.Tensor, K: int, P: int,
                 replicas: torch.Tensor) -> torch.Tensor:
    """One overflow level of :func:`torchrings.step_table.splice_replicas`, in C: the
    ``(K, Q)`` table of the columns ``rows`` (from ``overflow_columns`` of the merged
    counts), each from the part or the old level."""
    m = part_slot.shape[0] // replicas.shape[0]
    Q = rows.shape[0]
    out = torch.empty((K, Q), dtype=torch.int32)
    owner = _owners(replicas, P // m)
    i32, i64 = torch.int32, torch.int64
    _kernel("splice_level").splice_level(
        _ptr(old, i32, "old level", "splice"), old.shape[1],
        _ptr(old_slot, i64, "old slot", "splice"), _ptr(part, i32, "part level", "splice"),
        part.shape[1], _ptr(part_slot, i64, "part slot", "splice"), K, old.shape[0],
        _ptr(rows, i64, "rows", "splice"), Q, P, m, owner.data_ptr(), out.data_ptr())
    return out


# ---------------------------------------------------------------------- the records
def records_active(t: torch.Tensor) -> bool:
    """Whether the records' ring-contact table and clusters on tensors like ``t`` run
    :func:`ring_contacts` and :func:`ring_components`: loaded, enabled, CPU (integer
    results: the same as the torch code of :mod:`torchrings.observables`). Loads the
    kernel on first use (:func:`load`)."""
    return t.device.type == "cpu" and _enabled and load()


#: Row width of :func:`ring_contacts`' first call (a dense packing has about 6 ring
#: neighbours; a wider row costs one more call).
RING_CONTACTS_WIDTH = 32

#: Cells the ring-contact grid may have per ring (beyond it, e.g. a ring far outside the
#: arena, :func:`ring_contacts` declines and the torch search runs).
GRID_CELLS_PER_RING = 4


def ring_contacts(centres: torch.Tensor, cutoff: float,
                  system: torch.Tensor | None, n_systems: int) -> torch.Tensor | None:
    """The ring-neighbour table of :func:`torchrings.observables.ring_neighbor_table`
    in C: the rings ``k != j`` of the same replica with ``(X_k - X_j)^2 + (Y_k - Y_j)^2
    <= cutoff^2``, computed in the centres' dtype as the torch code computes it, rows
    ascending, padded with ``R``, ``max(widest row, 1)`` wide (int64). Candidates come
    from a grid of cells a little wider than ``cutoff``, per replica, with a 3 x 3
    stencil. None where the grid would be too large, or for input the torch search
    handles itself (a negative cutoff or replica id): the caller then searches in
    torch."""
    lib = _kernel("ring_contacts")
    R = centres.shape[0]
    if (centres.dtype not in (torch.float32, torch.float64) or R == 0
            or centres.shape != (R, 2) or not cutoff >= 0):
        return None  # the torch search answers (or raises) for these
    c = centres.detach()
    cx, cy = c[:, 0].contiguous(), c[:, 1].contiguous()
    B = 1
    sys = None
    if system is not None:
        sys = system.to(torch.int64).contiguous()
        if sys.shape != (R,) or int(sys.min()) < 0:
            return None
        B = int(sys.max()) + 1  # the grid's replicas: whatever ids the rings carry
    kernel = lib.ring_contacts_f32 if c.dtype == torch.float32 else lib.ring_contacts_f64
    cell = cutoff * (1.0 + 1e-5) + 1e-12  # covers the rounding of the accepted pairs
    args = (cx.data_ptr(), cy.data_ptr(), None if sys is None else sys.data_ptr(), R, B,
            cutoff * cutoff, cell, GRID_CELLS_PER_RING * R + 4096)
    W = RING_CONTACTS_WIDTH
    for _ in range(2):  # one call, a second only if some row is wider than the guess
        table = torch.empty(R, W, dtype=torch.int64)
        widest = kernel(*args, W, torch.get_num_threads(), table.data_ptr())
        if widest < -1:
            raise MemoryError("native.ring_contacts: out of memory for the cell grid")
        if widest < 0:
            return None
        if widest <= W:
            break
        W = int(widest)
    table = table[:, :max(int(widest), 1)].contiguous()
    return table


def ring_components(table: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """:func:`torchrings.observables.connected_components` in C (union-find): for each
    active ring the smallest ring of its component under ``table``'s edges between
    active rings, -1 for the others."""
    lib = _kernel("ring_components")
    R, W = table.shape
    if active.shape != (R,):
        raise ValueError(f"ring_components: active must be ({R},), got {tuple(active.shape)}")
    table = table.to(torch.int64).contiguous()
    top = int(table.max()) if table.numel() else R
    if top > R:
        raise IndexError(f"ring_components: a table entry {top} is beyond the sentinel {R}")
    t = _ptr(table, torch.int64, "table", "ring_components")
    flags = active.to(torch.bool).contiguous()
    labels = torch.empty(R, dtype=torch.int64)
    lib.ring_components(t, R, W, flags.data_ptr(), labels.data_ptr())
    return labels
