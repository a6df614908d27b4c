// Interval bound propagation through a ReLU network, fused per layer: reach's native kernel.
//
// The formulas are reach/domains/interval.py's `_propagate`, operation for operation:
//   input widening   lo' = down(lo - (u32 |lo| + t32)),  hi' = up(hi + (u32 |hi| + t32))
//   per layer        c = (lo + hi) / 2,  r = (hi - lo) / 2,  m = max(|lo|, |hi|)
//                    zc = W c + b,  zr = |W| r,  mag = |W| m + |b|,  err = rel mag + abs
//                    z_lo = down((zc - zr) - err),  z_hi = up((zc + zr) + err)
//                    x = max(z, 0) after a ReLU layer
// with `down` and `up` the next float toward -inf and +inf (torch.nextafter). Only the order of
// the additions inside the three sums differs from torch's (here: over the inputs in order, one
// accumulator per box), which reach/rounding.py's error model covers (any order, with or
// without fused multiply-adds, with or without flushing subnormals). The build
// (reach/native.py) compiles this file without -ffast-math or any of its parts: no
// reassociation across the formulas, IEEE comparisons, NaN and infinities kept.
//
// Layout: boxes are processed in tiles of one vector (8 float32 or 4 float64 boxes), every
// quantity of a layer held as one vector per neuron, one lane per box, so the arithmetic is
// vector arithmetic whatever the layer widths; JB output neurons are computed together, sharing
// the loads of the inputs' centre, radius and magnitude. Threads split the batch into
// contiguous ranges of tiles.

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <limits>
#include <thread>
#include <vector>

#include "parallel.h"
#include "vec.h"

namespace {

constexpr int JB = 4;  // output neurons computed together (they share the loads of c, r, m)

template <typename T>
struct Kernel {
    typedef typename reach_native::Vec<T>::V V;
    static constexpr int TILE = reach_native::lanes<T>();  // boxes per tile: one lane each

    static V splat(T x) { return V{} + x; }
    static V vabs(V x) { return reach_native::vabs<T>(x); }
    static V up(V x) { return reach_native::vup<T>(x); }
    static V down(V x) { return reach_native::vdown<T>(x); }
};

template <typename T>
struct Net {
    int64_t B;
    int32_t L;
    const int32_t* dims;  // L + 1 widths
    const int32_t* relu;  // L flags
    const T* const* W;    // L row-major (n_out, n_in)
    const T* const* b;    // L (n_out,)
    const double* rel;    // L relative error coefficients (0 when not sound)
    const double* abs_;   // L absolute error terms
    const T* lo;          // (B, n_0)
    const T* hi;
    T* in_lo;             // (B, n_0): the widened input box
    T* in_hi;
    T* const* z_lo;       // L (B, n_k): every layer's pre-activation bounds
    T* const* z_hi;
    bool sound;
    // W and |W| regrouped in blocks of JB rows, zero-padded: Wb[k][(j / JB) 2 n_in JB + i JB +
    // j % JB] = W[j][i], and |W[j][i]| n_in JB further on
    std::vector<std::vector<T>> Wb;
};

template <typename T>
void run_tiles(const Net<T>& net, reach_native::Chunks& next) {
    typedef Kernel<T> K;
    typedef typename K::V V;
    constexpr int TILE = K::TILE;
    int width = 0;
    for (int k = 0; k <= net.L; ++k) width = std::max(width, int(net.dims[k]));
    width += JB;  // room for a zero-padded last block
    // x_lo, x_hi: the current layer's input box, one vector of boxes per neuron; c, r, m: its
    // centre, radius and magnitude; next_lo, next_hi: the layer's output, then the next input
    std::vector<V> buf(size_t(7) * width);
    V* x_lo = buf.data();
    V* x_hi = x_lo + width;
    V* c = x_hi + width;
    V* r = c + width;
    V* m = r + width;
    V* next_lo = m + width;
    V* next_hi = next_lo + width;
    const V u32 = K::splat(T(1.0 / 16777216.0));  // 2^-24: float32's unit roundoff, exact in T
    const V t32 = K::splat(T(std::numeric_limits<float>::min()));
    const V zero = V{};
    const int n0 = net.dims[0];
    int64_t tile_begin, tile_end;
    while (next(tile_begin, tile_end))
    for (int64_t tile = tile_begin; tile < tile_end; ++tile) {
        const int64_t b0 = tile * TILE;
        const int nb = int(std::min<int64_t>(TILE, net.B - b0));
        // load the tile transposed; a short last tile repeats its last box (computed, not written)
        for (int i = 0; i < n0; ++i) {
            V l{}, h{};
            for (int t = 0; t < TILE; ++t) {
                const int64_t bb = b0 + std::min(t, nb - 1);
                l[t] = net.lo[bb * n0 + i];
                h[t] = net.hi[bb * n0 + i];
            }
            if (net.sound) {
                l = K::down(l - (u32 * K::vabs(l) + t32));
                h = K::up(h + (u32 * K::vabs(h) + t32));
            }
            x_lo[i] = l;
            x_hi[i] = h;
            for (int t = 0; t < nb; ++t) {
                net.in_lo[(b0 + t) * n0 + i] = l[t];
                net.in_hi[(b0 + t) * n0 + i] = h[t];
            }
        }
        for (int k = 0; k < net.L; ++k) {
            const int n_in = net.dims[k], n_out = net.dims[k + 1];
            const V rel = K::splat(T(net.rel[k])), ab = K::splat(T(net.abs_[k]));
            for (int i = 0; i < n_in; ++i) {
                const V l = x_lo[i], h = x_hi[i];
                c[i] = (l + h) / 2;
                r[i] = (h - l) / 2;
                const V al = K::vabs(l), ah = K::vabs(h);
                m[i] = ((al != al) | (al > ah)) ? al : ah;  // torch.maximum: NaN propagates
            }
            const T* Wk = net.Wb[k].data();
            const T* bk = net.b[k];
            T* out_lo = net.z_lo[k];
            T* out_hi = net.z_hi[k];
            const bool relu = net.relu[k] != 0;
            for (int j0 = 0; j0 < n_out; j0 += JB) {
                V zc[JB], zr[JB], mag[JB];
                for (int q = 0; q < JB; ++q) zc[q] = zr[q] = mag[q] = zero;
                const T* Wj = Wk + size_t(j0) * 2 * n_in;  // block j0 / JB: JB weights per input
                const T* Aj = Wj + size_t(n_in) * JB;       // and their magnitudes
                for (int i = 0; i < n_in; ++i) {
                    const V ci = c[i], ri = r[i], mi = m[i];
                    for (int q = 0; q < JB; ++q) {
                        const T w = Wj[i * JB + q], aw = Aj[i * JB + q];
                        zc[q] += w * ci;
                        zr[q] += aw * ri;
                        mag[q] += aw * mi;
                    }
                }
                const int jb = std::min(JB, n_out - j0);
                for (int q = 0; q < jb; ++q) {
                    const int j = j0 + q;
                    const T bj = bk[j], abj = bj < 0 ? -bj : bj;
                    const V centre = zc[q] + bj;
                    V l = centre - zr[q], h = centre + zr[q];
                    if (net.sound) {
                        const V err = rel * (mag[q] + abj) + ab;
                        l = K::down(l - err);
                        h = K::up(h + err);
                    }
                    for (int t = 0; t < nb; ++t) {
                        out_lo[(b0 + t) * n_out + j] = l[t];
                        out_hi[(b0 + t) * n_out + j] = h[t];
                    }
                    // clamp(min=0) after a ReLU: NaN stays NaN
                    next_lo[j] = relu ? ((l < 0) ? zero : l) : l;
                    next_hi[j] = relu ? ((h < 0) ? zero : h) : h;
                }
            }
            std::swap(x_lo, next_lo);
            std::swap(x_hi, next_hi);
        }
    }
}

template <typename T>
int run(Net<T>& net, int threads) {
    if (net.B <= 0) return 0;
    net.Wb.resize(net.L);
    for (int k = 0; k < net.L; ++k) {
        const int n_in = net.dims[k], n_out = net.dims[k + 1];
        const int blocks = (n_out + JB - 1) / JB;
        std::vector<T>& w = net.Wb[k];
        w.assign(size_t(blocks) * 2 * n_in * JB, T(0));
        for (int j = 0; j < n_out; ++j)
            for (int i = 0; i < n_in; ++i) {
                const T x = net.W[k][size_t(j) * n_in + i];
                const size_t at = size_t(j / JB) * 2 * n_in * JB + size_t(i) * JB + j % JB;
                w[at] = x;
                w[at + size_t(n_in) * JB] = x < 0 ? -x : x;
            }
    }
    constexpr int TILE = Kernel<T>::TILE;
    const int64_t tiles = (net.B + TILE - 1) / TILE;
    threads = int(std::max<int64_t>(1, std::min<int64_t>(threads, tiles / 64)));  // 512 boxes a thread at least
    reach_native::share(tiles, 16, threads, [&](reach_native::Chunks& next) { run_tiles(net, next); });
    return 0;
}

}  // namespace

extern "C" {

// The kernels' interface version: reach/native/__init__.py refuses a library that reports another.
int reach_native_version() { return 2; }

int reach_interval_f32(int64_t B, int32_t L, const int32_t* dims, const int32_t* relu, const float* const* W,
                       const float* const* b, const double* rel, const double* abs_, const float* lo,
                       const float* hi, float* in_lo, float* in_hi, float* const* z_lo, float* const* z_hi,
                       int32_t sound, int32_t threads) {
    Net<float> net{B, L, dims, relu, W, b, rel, abs_, lo, hi, in_lo, in_hi, z_lo, z_hi, sound != 0, {}};
    return run(net, threads);
}

int reach_interval_f64(int64_t B, int32_t L, const int32_t* dims, const int32_t* relu, const double* const* W,
                       const double* const* b, const double* rel, const double* abs_, const double* lo,
                       const double* hi, double* in_lo, double* in_hi, double* const* z_lo, double* const* z_hi,
                       int32_t sound, int32_t threads) {
    Net<double> net{B, L, dims, relu, W, b, rel, abs_, lo, hi, in_lo, in_hi, z_lo, z_hi, sound != 0, {}};
    return run(net, threads);
}
}
