// DeepPoly through a ReLU network, one box at a time: reach's native kernel.
//
// The formulas are reach/domains/deeppoly.py's (`DeepPoly.run` with known and given bounds,
// split constraints, slopes, branching scores and output-only calls; without multipliers),
// operation for operation, for one box: per layer the interval bounds from the previous
// layer's box intersected with plain interval propagation, then, from the second layer on, the
// back-substitution chain for the neurons unstable in this box (every neuron for the output
// layer), concretised on every earlier layer's box and the best kept, then the given bounds,
// with the same rounding charges (the input and layer boxes' slack, the substitution error v,
// 2u of each constant update and concretisation, outward roundings, the ReLU's upper line
// rounded up). What differs from the torch code: the order of the additions inside each sum
// (covered by reach/rounding.py's error model: any order, with or without fused multiply-adds
// or flushed subnormals), the rows of a chain (this box's unstable neurons; torch takes those
// of the whole batch and keeps, per box, only its unstable ones: the same values), the
// batch-wide first step (torch's `_shared_relu_step`, another rounding of the same product,
// charged by the same v) and the pre-scaled box vectors (torch's guard against subnormal
// products in large batches; the charges do not depend on it). Built without -ffast-math
// (reach/native/__init__.py).
//
// Scalars that torch multiplies as Python floats are passed as doubles and cast to T here, as
// torch casts them for a T tensor (float32: 1 + 2^-24 becomes 1).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <thread>
#include <vector>

#include "parallel.h"
#include "vec.h"

namespace {

template <typename T>
struct BitsOf;
template <>
struct BitsOf<float> {
    typedef int32_t I;
    typedef reach_native::Vec<float>::V V;
    typedef reach_native::Vec<float>::I IV;
};
template <>
struct BitsOf<double> {
    typedef int64_t I;
    typedef reach_native::Vec<double>::V V;
    typedef reach_native::Vec<double>::I IV;
};

// Rows and per-neuron vectors are stored padded with zeros to a whole number of vectors, so the
// inner loops are vector loops without tails (an exact zero changes no sum).
using reach_native::lanes;
using reach_native::vabs;
using reach_native::vdown;
using reach_native::vup;

template <typename T>
inline int padded(int n) {
    return (n + lanes<T>() - 1) / lanes<T>() * lanes<T>();
}

template <typename T>
inline T hsum(typename BitsOf<T>::V v) {  // the lanes' sum, as a tree (any order is covered)
    T w[lanes<T>()];
    for (int t = 0; t < lanes<T>(); ++t) w[t] = v[t];
    for (int h = lanes<T>() / 2; h > 0; h /= 2)
        for (int t = 0; t < h; ++t) w[t] = w[t] + w[t + h];
    return w[0];
}

// The four lanes' sums of a, b, c, d at once, by halving shuffles (any order is covered):
// out[0..3] = (sum a, sum b, sum c, sum d). GCC before 12 lacks __builtin_shufflevector: there
// each sum is hsum's tree.
#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
inline void hsum4(BitsOf<float>::V a, BitsOf<float>::V b, BitsOf<float>::V c, BitsOf<float>::V d, float* out) {
    typedef BitsOf<float>::V V;
    const V ab = __builtin_shufflevector(a, b, 0, 1, 2, 3, 8, 9, 10, 11) + __builtin_shufflevector(a, b, 4, 5, 6, 7, 12, 13, 14, 15);
    const V cd = __builtin_shufflevector(c, d, 0, 1, 2, 3, 8, 9, 10, 11) + __builtin_shufflevector(c, d, 4, 5, 6, 7, 12, 13, 14, 15);
    const V q = __builtin_shufflevector(ab, cd, 0, 1, 4, 5, 8, 9, 12, 13) + __builtin_shufflevector(ab, cd, 2, 3, 6, 7, 10, 11, 14, 15);
    const V r = __builtin_shufflevector(q, q, 0, 2, 4, 6, 0, 2, 4, 6) + __builtin_shufflevector(q, q, 1, 3, 5, 7, 1, 3, 5, 7);
    for (int t = 0; t < 4; ++t) out[t] = r[t];
}

inline void hsum4(BitsOf<double>::V a, BitsOf<double>::V b, BitsOf<double>::V c, BitsOf<double>::V d, double* out) {
    typedef BitsOf<double>::V V;
    const V ab = __builtin_shufflevector(a, b, 0, 1, 4, 5) + __builtin_shufflevector(a, b, 2, 3, 6, 7);
    const V cd = __builtin_shufflevector(c, d, 0, 1, 4, 5) + __builtin_shufflevector(c, d, 2, 3, 6, 7);
    const V r = __builtin_shufflevector(ab, cd, 0, 2, 4, 6) + __builtin_shufflevector(ab, cd, 1, 3, 5, 7);
    for (int t = 0; t < 4; ++t) out[t] = r[t];
}
#else
template <typename V, typename T>
inline void hsum4(V a, V b, V c, V d, T* out) {
    out[0] = hsum<T>(a);
    out[1] = hsum<T>(b);
    out[2] = hsum<T>(c);
    out[3] = hsum<T>(d);
}
#endif

template <typename T>
inline typename BitsOf<T>::V vload(const T* p) {
    typename BitsOf<T>::V v;
    __builtin_memcpy(&v, p, sizeof(v));
    return v;
}

template <typename T>
inline void vstore(T* p, typename BitsOf<T>::V v) {
    __builtin_memcpy(p, &v, sizeof(v));
}

// out_s[0 .. NC vectors) = sum over j in `cols` of m_s[j] A[j][0 .. NC vectors) for the ROWS rows
// m_0, m_1 (ms, `mstride` apart), A's rows `stride` apart: ROWS NC accumulators held in
// registers, each sum over the columns in order. A column left out of `cols` is one where every
// m_s is an exact 0 (a dead neuron's): its terms are exact zeros, which change no sum.
template <typename T, int NC, int ROWS>
inline void gemv_block(const T* ms, size_t mstride, const int* cols, int n, const T* A, size_t stride, T* out,
                       size_t ostride) {
    typedef typename BitsOf<T>::V V;
    constexpr int VL = lanes<T>();
    V acc[ROWS][NC];
    for (int s = 0; s < ROWS; ++s)
        for (int q = 0; q < NC; ++q) acc[s][q] = V{};
    for (int jj = 0; jj < n; ++jj) {
        const int j = cols[jj];
        const T* row = A + size_t(j) * stride;
        V mj[ROWS];
        for (int s = 0; s < ROWS; ++s) mj[s] = V{} + ms[s * mstride + j];
        for (int q = 0; q < NC; ++q) {
            const V w = vload<T>(row + q * VL);
            for (int s = 0; s < ROWS; ++s) acc[s][q] += mj[s] * w;
        }
    }
    for (int s = 0; s < ROWS; ++s)
        for (int q = 0; q < NC; ++q) vstore<T>(out + s * ostride + q * VL, acc[s][q]);
}

// rows (ROWS of them) times A over `cols`, `chunks` vectors of output, in blocks of at most 4
template <typename T, int ROWS>
inline void gemv_rows(const T* ms, size_t mstride, const int* cols, int n, const T* A, size_t stride, int chunks,
                      T* out, size_t ostride) {
    constexpr int VL = lanes<T>();
    int c = 0;
    for (; c + 4 <= chunks; c += 4) gemv_block<T, 4, ROWS>(ms, mstride, cols, n, A + c * VL, stride, out + c * VL, ostride);
    switch (chunks - c) {
        case 3: gemv_block<T, 3, ROWS>(ms, mstride, cols, n, A + c * VL, stride, out + c * VL, ostride); break;
        case 2: gemv_block<T, 2, ROWS>(ms, mstride, cols, n, A + c * VL, stride, out + c * VL, ostride); break;
        case 1: gemv_block<T, 1, ROWS>(ms, mstride, cols, n, A + c * VL, stride, out + c * VL, ostride); break;
        default: break;
    }
}


// nextafter toward +inf / -inf exactly as torch.nextafter
template <typename T>
inline T up(T x) {
    typedef typename BitsOf<T>::I I;
    if (x != x || x == std::numeric_limits<T>::infinity()) return x;
    if (x == 0) return std::numeric_limits<T>::denorm_min();
    I bits;
    std::memcpy(&bits, &x, sizeof(T));
    bits += (x > 0) ? 1 : -1;
    T y;
    std::memcpy(&y, &bits, sizeof(T));
    return y;
}

template <typename T>
inline T down(T x) {
    return -up<T>(-x);
}

template <typename T>
inline T absval(T x) {
    return std::fabs(x);
}

template <typename T>
inline T tmax(T a, T b) {  // torch.maximum: NaN propagates
    return (a != a || a > b) ? a : b;
}

template <typename T>
inline T tmin(T a, T b) {  // torch.minimum
    return (a != a || a < b) ? a : b;
}

// Per layer k, the coefficients deeppoly.py computes in Python (doubles).
struct Coef {
    double layer_rel, layer_abs;  // interval's error term: layer_rel * mag + layer_abs
    double net_rel, net_abs;      // the network's own error eps = net_rel * mag + net_abs (0 if not evaluated)
    double v_zmax, v_mag, v_eps, v_up, v_tiny2;  // v = (zmax v_zmax + mag v_mag + eps v_eps) v_up + v_tiny2
    double box_rel, box_abs;      // x_{k+1}'s box slack: box_rel max(|lo|, |hi|) + box_abs
};

// The weights laid out for the loops, built once per network (reach_deeppoly_layout_*) or per call.
template <typename T>
struct Layout {
    std::vector<std::vector<T>> Wp;  // W[k] with rows padded to padded(n_in) (zeros)
    std::vector<std::vector<T>> WTp;  // W[k] transposed, rows padded to padded(n_out) (zeros)
    std::vector<std::vector<T>> AWTp;  // |W[k]| transposed, the same layout
    std::vector<std::vector<T>> bp, abp;  // b[k] and |b[k]| padded to padded(n_out) (zeros)
};

template <typename T>
Layout<T>* make_layout(int L, const int32_t* dims, const T* const* W, const T* const* b) {
    Layout<T>* lay = new Layout<T>();
    lay->Wp.resize(L);
    lay->WTp.resize(L);
    lay->AWTp.resize(L);
    lay->bp.resize(L);
    lay->abp.resize(L);
    for (int k = 0; k < L; ++k) {
        const int n_in = dims[k], n_out = dims[k + 1], p = padded<T>(n_in), po = padded<T>(n_out);
        lay->Wp[k].assign(size_t(n_out) * p, T(0));
        for (int j = 0; j < n_out; ++j)
            std::memcpy(lay->Wp[k].data() + size_t(j) * p, W[k] + size_t(j) * n_in, sizeof(T) * n_in);
        lay->WTp[k].assign(size_t(n_in) * po, T(0));
        lay->AWTp[k].assign(size_t(n_in) * po, T(0));
        lay->bp[k].assign(po, T(0));
        lay->abp[k].assign(po, T(0));
        for (int j = 0; j < n_out; ++j) {
            lay->bp[k][j] = b[k][j];
            lay->abp[k][j] = absval(b[k][j]);
        }
        for (int j = 0; j < n_out; ++j)
            for (int i = 0; i < n_in; ++i) {
                const T w = W[k][size_t(j) * n_in + i];
                lay->WTp[k][size_t(i) * po + j] = w;
                lay->AWTp[k][size_t(i) * po + j] = absval(w);
            }
    }
    return lay;
}

template <typename T>
struct Net {
    int64_t B;
    int32_t L;
    const int32_t* dims;
    const int32_t* relu;
    const T* const* W;  // (n_out, n_in) row-major
    const T* const* b;
    const Coef* coef;
    double in_box_rel, in_box_abs;  // the input box's slack
    double u;                       // unit roundoff (0 when not sound)
    bool sound;
    bool refine_stable;
    const T* lo;  // (B, n0): the input box, already widened
    const T* hi;
    T* const* z_lo;  // L (B, n_k)
    T* const* z_hi;
    T* lin_A;  // (B, 2 n_L, n0): the output chain's final rows (upper rows, then negated lower rows)
    T* lin_a;  // (B, 2 n_L)
    const T* const* known_lo;  // null, or L entries (B, n_k) each, null where not known: bounds proved before
    const T* const* known_hi;
    const T* const* given_lo;  // null, or L entries (B, n_k) each, null where none: bounds or split constraints
    const T* const* given_hi;
    uint8_t* infeasible;       // (B,): 1 where given bounds crossed (no input satisfies them); with given only
    T* const* scores;          // null, or L entries (B, n_k), null where not wanted: BaBSR's intercept scores
    const T* const* alpha;     // null, or L entries (B, n_k), null where not given: lower slopes in [0, 1]
    bool output_only;          // back-substitute the output layer only (hidden layers: interval and given)
    const Layout<T>* lay;      // the weights as the loops read them
};

template <typename T>
struct Scratch {
    // per layer, this box: z bounds, relaxation, x_{k+1}'s box vectors, the substitution constants
    std::vector<std::vector<T>> zl, zh, su, tu, sl, lower, upper, cneg, cpos;
    std::vector<T> xl, xh, il, ih, mag, eps, izl, izh, imag, in_lower, in_upper;
    std::vector<T> lam, M, a, best, work, score, alpha;
    std::vector<int> rows;
    std::vector<std::vector<int>> live;  // per layer: the neurons not dead in this box (M's nonzero columns)
    std::vector<int> n_live;
};

// Three products over the inputs in one pass (they share the loop and the loads of |W|):
// zc = W c, zr = |W| r, mm = |W| mx for NC vectors of outputs.
template <typename T, int NC>
inline void affine_block(const T* c, const T* r, const T* mx, int n_in, const T* WT, const T* AWT, size_t po,
                         T* zc, T* zr, T* mm) {
    typedef typename BitsOf<T>::V V;
    constexpr int VL = lanes<T>();
    V ac[NC], ar[NC], am[NC];
    for (int q = 0; q < NC; ++q) ac[q] = ar[q] = am[q] = V{};
    for (int i = 0; i < n_in; ++i) {
        const V cv = V{} + c[i], rv = V{} + r[i], mv = V{} + mx[i];
        const T* w = WT + size_t(i) * po;
        const T* aw = AWT + size_t(i) * po;
        for (int q = 0; q < NC; ++q) {
            const V a = vload<T>(aw + q * VL);
            ac[q] += vload<T>(w + q * VL) * cv;
            ar[q] += a * rv;
            am[q] += a * mv;
        }
    }
    for (int q = 0; q < NC; ++q) {
        vstore<T>(zc + q * VL, ac[q]);
        vstore<T>(zr + q * VL, ar[q]);
        vstore<T>(mm + q * VL, am[q]);
    }
}

template <typename T>
void affine_interval(const T* WT, const T* AWT, const T* bp, const T* abp, int n_in, int n_out, const T* xl,
                     const T* xh, T rel, T ab, bool sound, T* work, T* mag, T* zl, T* zh) {
    // mag = |W| max(|xl|, |xh|) + |b|; z = [W c + b -+ |W| r] -+ (rel mag + ab), outward. WT and
    // AWT are W and |W| transposed, (n_in, padded(n_out)) with zero padding, bp and abp the bias
    // and its magnitude padded: each sum runs over the inputs in order, one lane per output
    // neuron; the padding lanes compute on zeros and are never read as neurons. `work`: 3 n_in
    // + 3 padded(n_out) scratch. zl, zh, mag: padded(n_out).
    typedef typename BitsOf<T>::V V;
    constexpr int VL = lanes<T>();
    const int po = padded<T>(n_out), chunks = po / VL;
    T* c = work;
    T* r = c + n_in;
    T* mx = r + n_in;
    T* zc = mx + n_in;
    T* zr = zc + po;
    T* mm = zr + po;
    for (int i = 0; i < n_in; ++i) {
        c[i] = (xl[i] + xh[i]) / 2;
        r[i] = (xh[i] - xl[i]) / 2;
        mx[i] = tmax(absval(xl[i]), absval(xh[i]));
    }
    int q = 0;
    for (; q + 4 <= chunks; q += 4) affine_block<T, 4>(c, r, mx, n_in, WT + q * VL, AWT + q * VL, po, zc + q * VL, zr + q * VL, mm + q * VL);
    switch (chunks - q) {
        case 3: affine_block<T, 3>(c, r, mx, n_in, WT + q * VL, AWT + q * VL, po, zc + q * VL, zr + q * VL, mm + q * VL); break;
        case 2: affine_block<T, 2>(c, r, mx, n_in, WT + q * VL, AWT + q * VL, po, zc + q * VL, zr + q * VL, mm + q * VL); break;
        case 1: affine_block<T, 1>(c, r, mx, n_in, WT + q * VL, AWT + q * VL, po, zc + q * VL, zr + q * VL, mm + q * VL); break;
        default: break;
    }
    const V relv = V{} + rel, abv = V{} + ab;
    for (int j = 0; j < po; j += VL) {
        const V centre = vload<T>(zc + j) + vload<T>(bp + j);
        const V m = vload<T>(mm + j) + vload<T>(abp + j);
        const V rr = vload<T>(zr + j);
        V l = centre - rr, h = centre + rr;
        if (sound) {
            const V err = relv * m + abv;
            l = vdown<T>(l - err);
            h = vup<T>(h + err);
        }
        vstore<T>(mag + j, sound ? m : V{});
        vstore<T>(zl + j, l);
        vstore<T>(zh + j, h);
    }
}

template <typename T>
T keep_best(T best, T c1, T c2, T a, T two_u, bool sound) {
    T val = c1 + c2 + a;
    if (sound) val = up<T>(val + two_u * (absval(c1) + absval(c2) + absval(a)));
    return tmin(best, val);
}

// Upper bounds of the rows [z_k[rows]; -z_k[rows]] (2R) into s.best, from layers 0..k-1 of s.
// Rows are stored with the padded width of the layer they are over.
template <typename T>
void backsubstitute(const Net<T>& net, Scratch<T>& s, int k, int R, bool keep_linear, int64_t box) {
    typedef typename BitsOf<T>::V V;
    constexpr int VL = lanes<T>();
    const int nk_in = net.dims[k], pk = padded<T>(nk_in);
    const T* Wk = net.lay->Wp[k].data();
    const T* bk = net.b[k];
    const T two_u = T(2 * net.u);
    const int R2 = 2 * R;
    // vectors are read from and written to the buffers by memcpy-free casts: the buffers are
    // std::vector<T> of whole vectors (unaligned loads through __builtin_memcpy compile to vmovups)
    auto load = [](const T* p) {
        V v;
        __builtin_memcpy(&v, p, sizeof(V));
        return v;
    };
    auto store = [](T* p, V v) { __builtin_memcpy(p, &v, sizeof(V)); };
    T* lam = s.lam.data();
    T* M = s.M.data();
    T* a = s.a.data();
    T* best = s.best.data();
    // rows [W; -W] over x_k, constants [b; -b] + [eps; eps]
    for (int r = 0; r < R; ++r) {
        const int j = s.rows[r];
        const T* Wj = Wk + size_t(j) * pk;
        for (int m = 0; m < pk; ++m) {
            lam[size_t(r) * pk + m] = Wj[m];
            lam[size_t(R + r) * pk + m] = -Wj[m];
        }
        a[r] = bk[j] + s.eps[j];
        a[R + r] = -bk[j] + s.eps[j];
    }
    for (int r = 0; r < R2; ++r) best[r] = std::numeric_limits<T>::infinity();
    const V zero = V{};
    for (int i = k - 1; i >= 0; --i) {
        // lam (R2, n_out_i) over x_{i+1} = relu(z_i): relax, concretise on x_{i+1}'s box, substitute z_i
        const int n_out = net.dims[i + 1], n_in = net.dims[i];
        const int po = padded<T>(n_out), pi = padded<T>(n_in);
        const bool concretise = i + 1 < k;
        const bool relu = net.relu[i] != 0;
        const T* su = s.su[i].data();
        const T* sl = s.sl[i].data();
        const T* cn = s.cneg[i].data();
        const T* cp = s.cpos[i].data();
        const T* lw = s.lower[i].data();
        const T* uw = s.upper[i].data();
        // BaBSR's intercept score of layer i (deeppoly.py _backsubstitute `scores`): what the upper
        // lines' intercepts mu cost the lower bounds, sum over the negated rows of Lambda+ mu
        T* sc = (keep_linear && relu && net.scores != nullptr && net.scores[i] != nullptr) ? s.score.data() : nullptr;
        const T* tu = s.tu[i].data();
        if (sc != nullptr) std::fill(sc, sc + po, T(0));
        for (int r = 0; r < R2; ++r) {
            const T* lr = lam + size_t(r) * po;
            T* Mr = M + size_t(r) * po;
            V s1 = zero, s2 = zero, c1 = zero, c2 = zero;
            const bool scored = sc != nullptr && r >= R;
            for (int j = 0; j < po; j += VL) {
                const V l = load(lr + j);
                const V P = (l < 0) ? zero : l;  // clamp(min=0)
                const V N = (l > 0) ? zero : l;  // clamp(max=0)
                if (scored) store(sc + j, load(sc + j) + P * load(tu + j));
                s1 += N * load(cn + j);
                s2 += P * load(cp + j);
                if (concretise) {
                    c1 += N * load(lw + j);
                    c2 += P * load(uw + j);
                }
                store(Mr + j, relu ? P * load(su + j) + N * load(sl + j) : l);
            }
            T sums[4];
            hsum4(s1, s2, c1, c2, sums);
            const T ar = a[r], t1 = sums[0], t2 = sums[1];
            if (concretise) best[r] = keep_best(best[r], sums[2], sums[3], ar, two_u, net.sound);
            T an = ar + t1 + t2;
            if (net.sound) an = an + two_u * (absval(ar) + absval(t1) + absval(t2));
            a[r] = an;
        }
        if (sc != nullptr) std::memcpy(net.scores[i] + box * n_out, sc, sizeof(T) * n_out);
        // lam = M W_i: (R2, n_in), two rows at a time (sharing W's loads), over the live columns
        const T* Wi = net.lay->Wp[i].data();
        const int* cols = s.live[i].data();
        const int n_cols = s.n_live[i];
        int r = 0;
        for (; r + 2 <= R2; r += 2)
            gemv_rows<T, 2>(M + size_t(r) * po, po, cols, n_cols, Wi, pi, pi / VL, lam + size_t(r) * pi, pi);
        if (r < R2) gemv_rows<T, 1>(M + size_t(r) * po, po, cols, n_cols, Wi, pi, pi / VL, lam + size_t(r) * pi, pi);
        for (r = 0; r < R2; ++r)  // an infinite M times a padding 0 is NaN: keep the padding 0
            for (int m = n_in; m < pi; ++m) lam[size_t(r) * pi + m] = 0;
    }
    // concretise on the input box
    const int n0 = net.dims[0], p0 = padded<T>(n0);
    const T* lw = s.in_lower.data();
    const T* uw = s.in_upper.data();
    for (int r = 0; r < R2; ++r) {
        const T* lr = lam + size_t(r) * p0;
        V c1 = zero, c2 = zero;
        for (int m = 0; m < p0; m += VL) {
            const V l = load(lr + m);
            c1 += ((l > 0) ? zero : l) * load(lw + m);
            c2 += ((l < 0) ? zero : l) * load(uw + m);
        }
        best[r] = keep_best(best[r], hsum<T>(c1), hsum<T>(c2), a[r], two_u, net.sound);
    }
    if (keep_linear) {
        for (int r = 0; r < R2; ++r)
            std::memcpy(net.lin_A + (box * R2 + r) * size_t(n0), lam + size_t(r) * p0, sizeof(T) * n0);
        std::memcpy(net.lin_a + box * size_t(R2), a, sizeof(T) * R2);
    }
}

template <typename T>
void box_vectors(const T* xl, const T* xh, int n, double rel, double ab, bool sound, T* lower, T* upper) {
    for (int j = 0; j < n; ++j) {
        const T c = (xl[j] + xh[j]) / 2;
        T w = (xh[j] - xl[j]) / 2;
        if (sound) w = w + T(rel) * tmax(absval(xl[j]), absval(xh[j])) + T(ab);
        lower[j] = c - w;
        upper[j] = c + w;
    }
}

// An infeasible box's outputs from layer k on: zeros (finite; the caller reads `infeasible`).
template <typename T>
void clear_box(const Net<T>& net, int k, int64_t bx) {
    const int L = net.L, n0 = net.dims[0], nL = net.dims[L];
    for (int q = k; q < L; ++q) {
        const int n = net.dims[q + 1];
        std::fill(net.z_lo[q] + bx * n, net.z_lo[q] + (bx + 1) * n, T(0));
        std::fill(net.z_hi[q] + bx * n, net.z_hi[q] + (bx + 1) * n, T(0));
    }
    if (L > 1) {
        std::fill(net.lin_A + bx * 2 * nL * size_t(n0), net.lin_A + (bx + 1) * 2 * nL * size_t(n0), T(0));
        std::fill(net.lin_a + bx * 2 * size_t(nL), net.lin_a + (bx + 1) * 2 * size_t(nL), T(0));
    }
    if (net.scores != nullptr)
        for (int q = 0; q < L; ++q)
            if (net.scores[q] != nullptr) {
                const int n = net.dims[q + 1];
                std::fill(net.scores[q] + bx * n, net.scores[q] + (bx + 1) * n, T(0));
            }
}

template <typename T>
void run_boxes(const Net<T>& net, reach_native::Chunks& next) {
    const int L = net.L;
    int width = 0;
    for (int k = 0; k <= L; ++k) width = std::max(width, int(net.dims[k]));
    // per thread, kept between calls: fresh buffers of this size cost page faults at every call
    // (mnist_fc's 784-input layers: most of a one-box call). Every buffer is re-assigned below,
    // so a call starts from the same zeros as with new ones.
    static thread_local Scratch<T> s;
    int rows_max = 1;  // the most rows a chain has: the neurons of a layer from the second on
    for (int k = 1; k < L; ++k) rows_max = std::max(rows_max, int(net.dims[k + 1]));
    const int pw = padded<T>(width);
    for (auto* v : {&s.zl, &s.zh, &s.su, &s.tu, &s.sl, &s.lower, &s.upper, &s.cneg, &s.cpos}) {
        v->resize(L);
        for (int k = 0; k < L; ++k) (*v)[k].assign(padded<T>(net.dims[k + 1]), T(0));  // the padding stays 0
    }
    for (auto* v : {&s.xl, &s.xh, &s.il, &s.ih, &s.mag, &s.eps, &s.izl, &s.izh, &s.imag, &s.in_lower, &s.in_upper})
        v->assign(pw, T(0));
    s.lam.assign(size_t(2) * rows_max * pw + lanes<T>(), T(0));
    s.M.assign(size_t(2) * rows_max * pw + lanes<T>(), T(0));
    s.a.assign(size_t(2) * rows_max, T(0));
    s.best.assign(size_t(2) * rows_max, T(0));
    s.work.assign(size_t(6) * pw, T(0));
    s.score.assign(pw, T(0));
    s.alpha.assign(pw, T(0));
    s.rows.assign(width, 0);
    s.live.resize(L);
    for (int k = 0; k < L; ++k) s.live[k].assign(net.dims[k + 1], 0);
    s.n_live.assign(L, 0);
    const int n0 = net.dims[0];
    int64_t begin, end;
    while (next(begin, end))
    for (int64_t bx = begin; bx < end; ++bx) {
        for (int i = 0; i < n0; ++i) {
            s.xl[i] = s.il[i] = net.lo[bx * n0 + i];
            s.xh[i] = s.ih[i] = net.hi[bx * n0 + i];
        }
        box_vectors(s.xl.data(), s.xh.data(), n0, net.in_box_rel, net.in_box_abs, net.sound, s.in_lower.data(),
                    s.in_upper.data());
        bool tightened = false;
        for (int k = 0; k < L; ++k) {
            const int n_in = net.dims[k], n_out = net.dims[k + 1];
            const Coef& cf = net.coef[k];
            const bool relu = net.relu[k] != 0, last = k == L - 1;
            T* zl = s.zl[k].data();
            T* zh = s.zh[k].data();
            affine_interval(net.lay->WTp[k].data(), net.lay->AWTp[k].data(), net.lay->bp[k].data(), net.lay->abp[k].data(), n_in, n_out,
                            s.xl.data(), s.xh.data(), T(cf.layer_rel), T(cf.layer_abs), net.sound, s.work.data(),
                            s.mag.data(), zl, zh);
            for (int j = 0; j < n_out; ++j)  // net_abs > 0 exactly when the layer is evaluated (and sound)
                s.eps[j] = cf.net_abs > 0 ? T(cf.net_rel) * s.mag[j] + T(cf.net_abs) : T(0);
            if (tightened) {  // plain interval propagation alongside (the same box until a chain tightened one)
                affine_interval(net.lay->WTp[k].data(), net.lay->AWTp[k].data(), net.lay->bp[k].data(), net.lay->abp[k].data(), n_in,
                                n_out, s.il.data(), s.ih.data(), T(cf.layer_rel), T(cf.layer_abs), net.sound,
                                s.work.data(), s.imag.data(), s.izl.data(), s.izh.data());
                for (int j = 0; j < n_out; ++j) {
                    zl[j] = tmax(zl[j], s.izl[j]);
                    zh[j] = tmin(zh[j], s.izh[j]);
                }
            } else {
                for (int j = 0; j < n_out; ++j) {
                    s.izl[j] = zl[j];
                    s.izh[j] = zh[j];
                }
            }
            if (net.known_lo != nullptr && net.known_lo[k] != nullptr && !last) {
                // bounds proved before for this box (deeppoly.py _intersect_known): intersected in
                // before the neurons to back-substitute are chosen; where the two would cross,
                // the box keeps its own. The plain interval chain (il, ih) does not take them.
                const T* kl = net.known_lo[k] + bx * n_out;
                const T* kh = net.known_hi[k] + bx * n_out;
                bool bad = false, changed = false;
                for (int j = 0; j < n_out; ++j) bad = bad || tmax(zl[j], kl[j]) > tmin(zh[j], kh[j]);
                if (!bad)
                    for (int j = 0; j < n_out; ++j) {
                        const T l = tmax(zl[j], kl[j]), h = tmin(zh[j], kh[j]);
                        changed = changed || l != zl[j] || h != zh[j];
                        zl[j] = l;
                        zh[j] = h;
                    }
                tightened = tightened || changed;
            }
            if (k > 0 && (last || !net.output_only)) {
                const bool every = last || !relu || net.refine_stable;
                int R = 0;
                for (int j = 0; j < n_out; ++j)
                    if (every || (zl[j] < 0 && zh[j] > 0)) s.rows[R++] = j;
                if (R > 0) {
                    tightened = true;
                    backsubstitute(net, s, k, R, last, bx);
                    for (int r = 0; r < R; ++r) {
                        const int j = s.rows[r];
                        zh[j] = tmin(zh[j], s.best[r]);
                        zl[j] = tmax(zl[j], -s.best[R + r]);
                    }
                }
            }
            if (net.given_lo != nullptr && net.given_lo[k] != nullptr) {
                // known bounds or split constraints (deeppoly.py `given`): intersected in after the
                // chain, before the relaxation; where they cross, no input of the box satisfies
                // them: the box is infeasible, its bounds 0 from here on, its chain not computed
                const T* gl = net.given_lo[k] + bx * n_out;
                const T* gh = net.given_hi[k] + bx * n_out;
                bool crossed = false;
                for (int j = 0; j < n_out; ++j) {
                    zl[j] = tmax(zl[j], gl[j]);
                    zh[j] = tmin(zh[j], gh[j]);
                    crossed = crossed || zl[j] > zh[j];
                }
                if (crossed) {
                    net.infeasible[bx] = 1;
                    clear_box(net, k, bx);
                    break;
                }
                if (k > 0)
                    tightened = true;  // as the torch code: the interval chain goes on alongside
                else
                    for (int j = 0; j < n_out; ++j) {  // layer 0's given bounds start the interval chain too
                        s.izl[j] = zl[j];
                        s.izh[j] = zh[j];
                    }
            }
            std::memcpy(net.z_lo[k] + bx * n_out, zl, sizeof(T) * n_out);
            std::memcpy(net.z_hi[k] + bx * n_out, zh, sizeof(T) * n_out);
            for (int j = 0; j < n_out; ++j) {
                s.xl[j] = relu ? (zl[j] < 0 ? T(0) : zl[j]) : zl[j];
                s.xh[j] = relu ? (zh[j] < 0 ? T(0) : zh[j]) : zh[j];
                s.il[j] = relu ? (s.izl[j] < 0 ? T(0) : s.izl[j]) : s.izl[j];
                s.ih[j] = relu ? (s.izh[j] < 0 ? T(0) : s.izh[j]) : s.izh[j];
            }
            if (last) break;
            // the ReLU's lines, x_{k+1}'s box, the substitution constants (deeppoly.py _relaxation,
            // _box_vectors, _subst_error, _substitution)
            // one lane per neuron; lanes past n_out are set to 0 (the chains' vector loops read
            // them as exact zeros)
            typedef typename BitsOf<T>::V V;
            typedef typename BitsOf<T>::IV IV;
            constexpr int VL = lanes<T>();
            const int po = padded<T>(n_out);
            T* su = s.su[k].data();
            T* tu = s.tu[k].data();
            T* sl = s.sl[k].data();
            T* lw = s.lower[k].data();
            T* uw = s.upper[k].data();
            T* cn = s.cneg[k].data();
            T* cp = s.cpos[k].data();
            const T* bk = net.lay->bp[k].data();
            const V zero = V{}, one_v = V{} + T(1);
            IV lane;
            for (int t = 0; t < VL; ++t) lane[t] = t;
            // given lower slopes of this layer's unstable neurons (deeppoly.py `alpha`, already
            // in [0, 1]), copied into a padded row for the vector loop
            const bool sloped = relu && net.alpha != nullptr && net.alpha[k] != nullptr;
            if (sloped) std::memcpy(s.alpha.data(), net.alpha[k] + bx * n_out, sizeof(T) * n_out);
            for (int j = 0; j < po; j += VL) {
                const IV valid = (lane + j) < n_out;
                const V l = vload<T>(zl + j), h = vload<T>(zh + j);
                V a = one_v, t = zero, b = one_v;  // upper slope, intercept, lower slope
                if (relu) {
                    const IV unstable = (l < 0) & (h > 0);
                    const V one = (l >= 0) ? one_v : zero;
                    V su_ = h / (unstable ? (h - l) : one_v);
                    V tu_;
                    if (net.sound) {
                        su_ = vup<T>(su_ * T(1 + 2 * net.u));
                        tu_ = vup<T>(-su_ * l * T(1 + net.u));
                    } else {
                        tu_ = -su_ * l;
                    }
                    a = unstable ? su_ : one;
                    t = unstable ? tu_ : zero;
                    b = unstable ? (sloped ? vload<T>(s.alpha.data() + j) : ((h > -l) ? one_v : zero)) : one;
                }
                vstore<T>(su + j, valid ? a : zero);
                vstore<T>(tu + j, valid ? t : zero);
                vstore<T>(sl + j, valid ? b : zero);
                // x_{k+1}'s box vectors (deeppoly.py _box_vectors)
                const V xl = vload<T>(s.xl.data() + j), xh = vload<T>(s.xh.data() + j);
                const V c = (xl + xh) / 2;
                V w = (xh - xl) / 2;
                if (net.sound) {
                    const V axl = vabs<T>(xl), axh = vabs<T>(xh);
                    w = w + T(cf.box_rel) * (((axl != axl) | (axl > axh)) ? axl : axh) + T(cf.box_abs);
                }
                vstore<T>(lw + j, valid ? c - w : zero);
                vstore<T>(uw + j, valid ? c + w : zero);
                // v and the substitution constants (deeppoly.py _subst_error, _substitution)
                V v = zero;
                if (net.sound) {
                    const V mg = vload<T>(s.mag.data() + j), ep = vload<T>(s.eps.data() + j);
                    if (relu) {
                        const V al = vabs<T>(l), ah = vabs<T>(h);
                        const V zmax = ((al != al) | (al > ah)) ? al : ah;
                        v = (zmax * T(cf.v_zmax) + mg * T(cf.v_mag) + ep * T(cf.v_eps)) * T(cf.v_up);
                    } else {
                        v = (mg * T(cf.v_mag) + ep) * T(cf.v_up);
                    }
                    v = v + T(cf.v_tiny2);
                }
                const V bj = vload<T>(bk + j);
                vstore<T>(cn + j, valid ? (relu ? b * (bj - v) : bj - v) : zero);
                vstore<T>(cp + j, valid ? (relu ? a * (bj + v) + t : bj + v) : zero);
            }
            int n_live = 0;
            for (int j = 0; j < n_out; ++j)
                if (su[j] != 0 || sl[j] != 0) s.live[k][n_live++] = j;
            s.n_live[k] = n_live;
        }
    }
}

template <typename T>
int run(Net<T>& net, int threads) {
    if (net.B <= 0) return 0;
    std::unique_ptr<Layout<T>> own;
    if (net.lay == nullptr) {
        own.reset(make_layout<T>(net.L, net.dims, net.W, net.b));
        net.lay = own.get();
    }
    threads = int(std::max<int64_t>(1, std::min<int64_t>(threads, net.B / 64)));
    reach_native::share(net.B, 32, threads, [&](reach_native::Chunks& next) { run_boxes(net, next); });
    return 0;
}

// What a call may add to the box: bounds proved before, given bounds or constraints, the scores
// wanted, the layout of the weights (each pointer null where absent).
template <typename T>
struct Extras {
    const T* const* known_lo;
    const T* const* known_hi;
    const T* const* given_lo;
    const T* const* given_hi;
    uint8_t* infeasible;
    T* const* scores;
    const T* const* alpha;
    const void* layout;
};

template <typename T>
int entry(int64_t B, int32_t L, const int32_t* dims, const int32_t* relu, const T* const* W, const T* const* b,
          const double* coef, const double* scalars, const T* lo, const T* hi, T* const* z_lo, T* const* z_hi,
          T* lin_A, T* lin_a, const Extras<T>* x, int32_t flags, int32_t threads) {
    // coef: 11 doubles per layer (Coef's fields in order); scalars: in_box_rel, in_box_abs, u
    if (x->given_lo != nullptr && x->infeasible == nullptr) return 1;
    Net<T> net{B, L, dims, relu, W, b, reinterpret_cast<const Coef*>(coef), scalars[0], scalars[1], scalars[2],
               (flags & 1) != 0, (flags & 2) != 0, lo, hi, z_lo, z_hi, lin_A, lin_a, x->known_lo, x->known_hi,
               x->given_lo, x->given_hi, x->infeasible, x->scores, x->alpha, (flags & 4) != 0,
               static_cast<const Layout<T>*>(x->layout)};
    return run(net, threads);
}

}  // namespace

static_assert(sizeof(Coef) == 11 * sizeof(double), "Coef is 11 doubles");

extern "C" {

void* reach_deeppoly_layout_f32(int32_t L, const int32_t* dims, const float* const* W, const float* const* b) {
    return make_layout<float>(L, dims, W, b);
}

void* reach_deeppoly_layout_f64(int32_t L, const int32_t* dims, const double* const* W, const double* const* b) {
    return make_layout<double>(L, dims, W, b);
}

void reach_deeppoly_layout_free_f32(void* p) { delete static_cast<Layout<float>*>(p); }

void reach_deeppoly_layout_free_f64(void* p) { delete static_cast<Layout<double>*>(p); }

int reach_deeppoly_f32(int64_t B, int32_t L, const int32_t* dims, const int32_t* relu, const float* const* W,
                       const float* const* b, const double* coef, const double* scalars, const float* lo,
                       const float* hi, float* const* z_lo, float* const* z_hi, float* lin_A, float* lin_a,
                       const void* extras, int32_t flags, int32_t threads) {
    return entry<float>(B, L, dims, relu, W, b, coef, scalars, lo, hi, z_lo, z_hi, lin_A, lin_a,
                        static_cast<const Extras<float>*>(extras), flags, threads);
}

int reach_deeppoly_f64(int64_t B, int32_t L, const int32_t* dims, const int32_t* relu, const double* const* W,
                       const double* const* b, const double* coef, const double* scalars, const double* lo,
                       const double* hi, double* const* z_lo, double* const* z_hi, double* lin_A, double* lin_a,
                       const void* extras, int32_t flags, int32_t threads) {
    return entry<double>(B, L, dims, relu, W, b, coef, scalars, lo, hi, z_lo, z_hi, lin_A, lin_a,
                         static_cast<const Extras<double>*>(extras), flags, threads);
}
}
