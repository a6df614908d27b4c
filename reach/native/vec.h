// The vector arithmetic both of reach's native kernels use: one vector of 8 float32 or 4 float64
// lanes (GCC / clang vector extensions, lowered to whatever SIMD the target has), and the
// outward steps and |x| exactly as torch computes them, lane by lane.
#pragma once

#include <cstdint>
#include <limits>

namespace reach_native {

template <typename T>
struct Vec;
template <>
struct Vec<float> {
    typedef float V __attribute__((vector_size(32)));
    typedef int32_t I __attribute__((vector_size(32)));  // the integer vector of the same lanes
};
template <>
struct Vec<double> {
    typedef double V __attribute__((vector_size(32)));
    typedef int64_t I __attribute__((vector_size(32)));
};

template <typename T>
constexpr int lanes() {
    return int(sizeof(typename Vec<T>::V) / sizeof(T));
}

// |x| with the sign bit cleared, as torch.abs (|-0| = +0, NaN stays NaN)
template <typename T>
inline typename Vec<T>::V vabs(typename Vec<T>::V x) {
    typedef typename Vec<T>::I I;
    const I mask = (I{} + 1) << (8 * sizeof(T) - 1);
    return (typename Vec<T>::V)((I)x & ~mask);
}

// nextafter(x, +inf), exactly as torch.nextafter: NaN and +inf unchanged, +-0 -> the smallest
// subnormal, otherwise one step of the bit pattern away from or toward zero
template <typename T>
inline typename Vec<T>::V vup(typename Vec<T>::V x) {
    typedef typename Vec<T>::V V;
    typedef typename Vec<T>::I I;
    const I bits = (I)x + ((x > 0) ? (I{} + 1) : (I{} - 1));
    V y = (V)bits;
    y = (x == 0) ? (V{} + std::numeric_limits<T>::denorm_min()) : y;
    return ((x != x) | (x == std::numeric_limits<T>::infinity())) ? x : y;
}

template <typename T>
inline typename Vec<T>::V vdown(typename Vec<T>::V x) {
    return -vup<T>(-x);
}

}  // namespace reach_native
