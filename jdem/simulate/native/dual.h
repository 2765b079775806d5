// Forward-mode dual numbers: a value with K tangents, for the kernels' tangent passes.
//
// The kernels are templates on their floating type T. Instantiated with T = Dual<V, K>, every
// operation carries K directional derivatives beside its value, by the rules of jax.jvp: sums and
// products by the product rule, comparisons and selects on the value (a select passes on the chosen
// operand's tangents, as jnp.where does), the rounding functions with zero tangents. So a kernel's
// tangent pass is the same code as its primal pass, operation for operation, and its derivatives are
// those of the JAX reference (which evaluates the same expressions) to round-off.
//
// Memory: in registers and in a kernel's own scratch a Dual<V, K> is 1 + K values of V, the value first; in a
// tile, its lanes are structure of arrays (Lanes); in the operands and results, the values and the tangents are
// apart, as XLA passes them (Column).

#pragma once

#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>

namespace jdem_native {

template <typename V, int K>
struct Dual {
  static_assert(std::is_floating_point_v<V> && K > 0, "Dual<V, K>: a floating type and at least one tangent");
  V v;
  V d[K];

  Dual() = default;
  Dual(V value) : v(value) {  // NOLINT: a constant is a dual number with zero tangents
    for (int k = 0; k < K; ++k) d[k] = V(0);
  }
  template <typename I, typename = std::enable_if_t<std::is_integral_v<I> || std::is_enum_v<I>>>
  Dual(I value) : Dual(static_cast<V>(value)) {}  // NOLINT

  friend Dual operator+(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v + b.v;
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] + b.d[k];
    return r;
  }
  friend Dual operator-(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v - b.v;
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] - b.d[k];
    return r;
  }
  friend Dual operator-(const Dual& a) {
    Dual r;
    r.v = -a.v;
    for (int k = 0; k < K; ++k) r.d[k] = -a.d[k];
    return r;
  }
  friend Dual operator*(const Dual& a, const Dual& b) {
    Dual r;
    r.v = a.v * b.v;
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] * b.v + a.v * b.d[k];
    return r;
  }
  friend Dual operator*(const Dual& a, V b) {
    Dual r;
    r.v = a.v * b;
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] * b;
    return r;
  }
  friend Dual operator*(V a, const Dual& b) { return b * a; }
  friend Dual operator/(const Dual& a, const Dual& b) {  // (a' b − a b') / b², as a' / b − (a / b) b' / b
    Dual r;
    r.v = a.v / b.v;
    const V inverse = V(1) / b.v;
    for (int k = 0; k < K; ++k) r.d[k] = (a.d[k] - r.v * b.d[k]) * inverse;
    return r;
  }
  Dual& operator+=(const Dual& b) { return *this = *this + b; }
  Dual& operator-=(const Dual& b) { return *this = *this - b; }

  friend bool operator<(const Dual& a, const Dual& b) { return a.v < b.v; }
  friend bool operator>(const Dual& a, const Dual& b) { return a.v > b.v; }
  friend bool operator<=(const Dual& a, const Dual& b) { return a.v <= b.v; }
  friend bool operator>=(const Dual& a, const Dual& b) { return a.v >= b.v; }
  friend bool operator==(const Dual& a, const Dual& b) { return a.v == b.v; }
  friend bool operator!=(const Dual& a, const Dual& b) { return a.v != b.v; }

  friend Dual sqrt(const Dual& a) {  // (√a)' = a' / (2 √a)
    Dual r;
    r.v = std::sqrt(a.v);
    const V half_inverse = V(0.5) / r.v;
    for (int k = 0; k < K; ++k) r.d[k] = a.d[k] * half_inverse;
    return r;
  }
  friend Dual fabs(const Dual& a) {  // |a|' = sign(a) a', 0 at 0 (jnp.abs)
    Dual r;
    r.v = std::fabs(a.v);
    const V sign = V(a.v > V(0)) - V(a.v < V(0));
    for (int k = 0; k < K; ++k) r.d[k] = sign * a.d[k];
    return r;
  }
  friend Dual hypot(const Dual& a, const Dual& b) { return sqrt(a * a + b * b); }
  friend Dual nearbyint(const Dual& a) { return Dual(std::nearbyint(a.v)); }
};

// c ? a : b, for a dual number part by part (a select of each value, which the compiler vectorises across a
// tile's lanes; the conditional operator on two dual numbers selects an address, which it does not).
template <typename T>
inline T select(bool c, const T& a, const T& b) {
  return c ? a : b;
}
template <typename V, int K>
inline Dual<V, K> select(bool c, const Dual<V, K>& a, const Dual<V, K>& b) {
  Dual<V, K> r;
  r.v = c ? a.v : b.v;
  for (int k = 0; k < K; ++k) r.d[k] = c ? a.d[k] : b.d[k];
  return r;
}

// N lanes of T, as a kernel's tile holds them (one lane per pair slot): for a float an array, for a dual
// number the value's N lanes, then each tangent's N lanes (structure of arrays), so that a loop over the
// lanes reads and writes each part with unit stride and the compiler vectorises it across lanes as it does
// the primal (an array of dual numbers would interleave them). `lanes[l]` reads lane l as a T and is
// assigned a T.
template <typename T, int64_t N>
struct Lanes {
  T lane[N];
  T& operator[](int64_t l) { return lane[l]; }
  const T& operator[](int64_t l) const { return lane[l]; }
};

template <typename V, int K, int64_t N>
struct Lanes<Dual<V, K>, N> {
  V value[N];
  V tangent[K][N];

  struct Lane {
    Lanes& lanes;
    int64_t l;
    operator Dual<V, K>() const { return static_cast<const Lanes&>(lanes)[l]; }  // NOLINT
    Lane& operator=(const Dual<V, K>& x) {
      lanes.value[l] = x.v;
      for (int k = 0; k < K; ++k) lanes.tangent[k][l] = x.d[k];
      return *this;
    }
  };
  Lane operator[](int64_t l) { return {*this, l}; }
  Dual<V, K> operator[](int64_t l) const {
    Dual<V, K> x;
    x.v = value[l];
    for (int k = 0; k < K; ++k) x.d[k] = tangent[k][l];
    return x;
  }
};

// An operand or a result of n values as a kernel addresses it: for a float, its array; for a dual number, the
// array of its values and, apart, its tangents as XLA passes them, a (K, n) array (tangent k of value i at
// tangent[k n + i]), so that a tangent pass reads and writes them where they are, without interleaving them.
// `member(m, n)` is member m's n values in a batch of such members (its tangents (K, n) after the m K n of the
// members before it).
template <typename T>
struct Column {
  T* data = nullptr;

  T get(int64_t i) const { return data[i]; }
  void set(int64_t i, const T& x) const { data[i] = x; }
  void add(int64_t i, const T& x) const { data[i] += x; }
  Column member(int64_t m, int64_t n) const { return {data + m * n}; }
  bool same_buffers(const Column& other) const { return data == other.data; }  // one aliased to the other
  // n values in `buffer` (of n kValuesPer<T> scalars): a float's, or a dual number's n values then its tangents
  static Column over(T* buffer, int64_t) { return {buffer}; }
};

template <typename V, int K>
struct Column<Dual<V, K>> {
  V* value = nullptr;
  V* tangent = nullptr;
  int64_t stride = 0;  // n, the values of one tangent

  Dual<V, K> get(int64_t i) const {
    Dual<V, K> x;
    x.v = value[i];
    for (int k = 0; k < K; ++k) x.d[k] = tangent[k * stride + i];
    return x;
  }
  void set(int64_t i, const Dual<V, K>& x) const {
    value[i] = x.v;
    for (int k = 0; k < K; ++k) tangent[k * stride + i] = x.d[k];
  }
  void add(int64_t i, const Dual<V, K>& x) const {
    value[i] += x.v;
    for (int k = 0; k < K; ++k) tangent[k * stride + i] += x.d[k];
  }
  Column member(int64_t m, int64_t n) const { return {value + m * n, tangent + m * K * n, n}; }
  bool same_buffers(const Column& other) const { return value == other.value && tangent == other.tangent; }
  static Column over(V* buffer, int64_t n) { return {buffer, buffer + n, n}; }
};

// True if x and (for a dual number) all its tangents are zero.
template <typename T>
inline bool all_zero(const T& x) {
  return x == T(0);
}
template <typename V, int K>
inline bool all_zero(const Dual<V, K>& x) {
  bool zero = x.v == V(0);
  for (int k = 0; k < K; ++k) zero = zero && x.d[k] == V(0);
  return zero;
}

// The floating type under T (V for Dual<V, K>), and a value's value.
template <typename T>
struct ScalarOfType {
  using type = T;
};
template <typename V, int K>
struct ScalarOfType<Dual<V, K>> {
  using type = V;
};
template <typename T>
using ScalarOf = typename ScalarOfType<T>::type;

template <typename T>
inline T value_of(T x) {
  return x;
}
template <typename V, int K>
inline V value_of(const Dual<V, K>& x) {
  return x.v;
}

// Values of ScalarOf<T> per T: 1 for a float, 1 + K for a dual number.
template <typename T>
constexpr int kValuesPer = static_cast<int>(sizeof(T) / sizeof(ScalarOf<T>));

template <typename T>
inline T infinity() {
  return T(std::numeric_limits<ScalarOf<T>>::infinity());
}

}  // namespace jdem_native
