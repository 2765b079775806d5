// What the native kernels share (jdem/simulate/native/*.cc): the spaces' nearest image and rotation,
// the work queue over XLA's thread pool, and the dispatch on the operands' floating type.

#pragma once

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <memory>
#include <string>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace jdem_native {

namespace ffi = xla::ffi;

// Unqualified in the templates below and in the kernels, so that a dual number's own (dual.h) is found for it.
using std::fabs;
using std::hypot;
using std::nearbyint;
using std::sqrt;

constexpr int kSpaceParameterCount = 8;
enum SpaceKind : int64_t { kFreeSpace = 0, kPeriodicBox = 1, kPeriodicSector = 2 };

// Vectors (3) rotated about z by `turns` in {-1, 0, 1} sector angles (PeriodicSector.rotate): the
// identity for turns = 0, as in every other space.
template <typename T>
inline void rotate(const T* v, int turns, T cosine, T sine, T* out) {
  if (turns == 0) {
    out[0] = v[0], out[1] = v[1], out[2] = v[2];
    return;
  }
  const T s = T(turns) * sine;
  out[0] = cosine * v[0] - s * v[1];
  out[1] = s * v[0] + cosine * v[1];
  out[2] = v[2];
}

// A member's space, from the kernels' space operand (8): box size x, y, z, periodic x, y, z (1 or 0), cos
// and sin of the sector angle; with the box's inverse sizes (taken once a member and pass), so that the
// nearest image of a pair slot multiplies instead of dividing (docs/performance.md, seventh pass).
// For a sector, also sin²(θ/2) = (1 − cos θ) / 2 of its angle θ (the direct image's shortcut in nearest_image).
template <typename T>
struct SpaceImage {
  int64_t kind;
  T size[3], inverse_size[3], periodic[3];
  T cosine, sine, half_angle_sine_squared;

  SpaceImage(int64_t space_kind, const T* space)
      : kind(space_kind), cosine(space[6]), sine(space[7]), half_angle_sine_squared((T(1) - space[6]) / T(2)) {
    for (int k = 0; k < 3; ++k) size[k] = space[k], inverse_size[k] = T(1) / space[k], periodic[k] = space[3 + k];
  }
};

// The image of j nearest to i (the space's `image`), and the turns applied to j to get it. In a periodic
// box, round((x_i - x_j) / L) is taken as round((x_i - x_j) * (1 / L)): the two differ only where the
// quotient is within an ulp of a half-integer, i.e. at a separation of half the box, never for neighbours.
template <typename T>
inline int nearest_image(const SpaceImage<T>& s, const T* xi, const T* xj, T* image) {
  if (s.kind == kPeriodicBox) {
    for (int k = 0; k < 3; ++k) {
      image[k] = xj[k] + s.periodic[k] * s.size[k] * nearbyint((xi[k] - xj[k]) * s.inverse_size[k]);
    }
    return 0;
  }
  if (s.kind == kPeriodicSector) {
    // j's rotated images lie 2 r_j sin(θ/2) from j in the x–y plane (r_j: j's distance from the axis), so
    // where i is less than half of h = r_j sin(θ/2) from j in that plane, both are at least 2h − h/2 = 1.5 h
    // from i in it, three times as far as j itself: the direct image is the nearest, as the comparison
    // below would find, and the candidates need not be formed (most pairs, away from the seams).
    const T dx = xi[0] - xj[0], dy = xi[1] - xj[1];
    const T axis_distance_squared = xj[0] * xj[0] + xj[1] * xj[1];
    if (T(4) * (dx * dx + dy * dy) < axis_distance_squared * s.half_angle_sine_squared) {
      for (int k = 0; k < 3; ++k) image[k] = xj[k];
      return 0;
    }
    const T cosine = s.cosine, sine = s.sine;
    T candidates[3][3];
    T distance2[3];
    for (int c = 0; c < 3; ++c) {
      rotate(xj, c - 1, cosine, sine, candidates[c]);
      T sum = T(0);
      for (int k = 0; k < 3; ++k) sum += (xi[k] - candidates[c][k]) * (xi[k] - candidates[c][k]);
      distance2[c] = sum;
    }
    const bool minus_nearer = distance2[0] < std::min(distance2[1], distance2[2]);
    const bool plus_nearer = distance2[2] < std::min(distance2[0], distance2[1]);
    const int turns = minus_nearer ? -1 : (plus_nearer ? 1 : 0);
    for (int k = 0; k < 3; ++k) image[k] = candidates[turns + 1][k];
    return turns;
  }
  for (int k = 0; k < 3; ++k) image[k] = xj[k];
  return 0;
}

// Runs run_item(0 .. items - 1) on the calling thread and on tasks of the pool. Items are claimed
// from a shared counter; the caller waits only for tasks that claimed one, so a task the pool starts
// late (or never) cannot block it, and a late task touches nothing but the shared queue.
struct WorkQueue {
  std::atomic<int64_t> next{0};
  std::atomic<int64_t> busy{0};
};

template <typename RunItem>
void run_items(ffi::ThreadPool& pool, int64_t items, const RunItem& run_item) {
  if (items == 1) {
    run_item(0);
    return;
  }
  auto queue = std::make_shared<WorkQueue>();
  auto work = [queue, items, &run_item]() {
    for (;;) {
      queue->busy.fetch_add(1);
      const int64_t item = queue->next.fetch_add(1);
      if (item >= items) {
        queue->busy.fetch_sub(1);
        return;
      }
      run_item(item);
      queue->busy.fetch_sub(1);
    }
  };
  const int64_t helpers = std::min<int64_t>(pool.num_threads(), items) - 1;
  for (int64_t h = 0; h < helpers; ++h) {
    // `work` refers to the caller's run_item: a task only calls it after claiming an item, and the
    // caller does not return before every claimed item is done.
    pool.Schedule([queue, items, work]() {
      if (queue->next.load() < items) work();
    });
  }
  work();
  while (queue->busy.load() != 0) std::this_thread::yield();
}

// body(T{}) for the operands' floating type T (double or float); any other type is an error.
template <typename Body>
ffi::Error with_float_type(ffi::DataType type, const char* pass, const Body& body) {
  switch (type) {
    case ffi::DataType::F64:
      return body(double{});
    case ffi::DataType::F32:
      return body(float{});
    default:
      return ffi::Error::InvalidArgument(std::string(pass) + ": float32 or float64 operands only");
  }
}

}  // namespace jdem_native
