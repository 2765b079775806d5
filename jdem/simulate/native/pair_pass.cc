// One fused pass over the pair slots: gathers, nearest image, kinematics, contact law, torques and the
// scatter of forces and torques onto the particles, for sphere-sphere contacts (JdemPairPass); and
// every particle against all of a cell's analytic walls (JdemWallsPass, at the end).
//
// The XLA FFI CPU kernel behind jdem.simulate.pair_pass.pair_pass (see that module). Per slot it does
// what the JAX reference there does (the space's image and rotations of j's vectors,
// jdem.contact.geometry.sphere_sphere_kinematics, jdem.contact.law.ContactLaw.evaluate,
// jdem.contact.geometry.contact_torque, then the scatter-adds onto i and j), operation for operation
// in the same order. Built with -ffp-contract=fast, as XLA's own code is, it agrees with the
// reference to round-off, not bitwise: the two compilers fuse different products into FMAs, and the
// scatter sums each particle's contacts in another order. XLA would write each of the law's ~40
// intermediates to memory and read it back, and gather and scatter in passes of their own; here a
// tile of slots stays in registers and L1, and its law is evaluated in SIMD lanes.
//
// Operands (B = product of the leading batch axes, C slots and N particles per batch member):
//   parameters (B, 9): k1, k2, phi_f, kc, gamma_n, kt, gamma_t, mu, dt (linear spring: k1 = k2 = kn)
//   space (B, 8): box size x, y, z, periodic x, y, z (1 or 0), cos and sin of the sector angle
//   pairs (B, C, 2) int32 (sentinel N in empty slots), active (B, C) bool,
//   radius (B, N), position, velocity, angular_velocity (B, N, 3),
//   max_overlap (B, C), tangential_spring (B, C, 3),
//   record (B,) bool, and the slot record of the last recorded pass: overlap, normal_force (B, C),
//   tangential_force (B, C, 3), branch (B, C) int8 (aliased to the results of the same names)
// Results: force (B, N, 3), torque (B, N, 3) on the particles; per slot overlap (B, C),
//   normal_force (B, C), tangential_force (B, C, 3), max_overlap (B, C), tangential_spring (B, C, 3),
//   branch (B, C) int8; largest_overlap (B,), the largest overlap of any slot (-1 if none is active).
// The slot record (overlap, normal_force, tangential_force, branch) is written only for members whose
// record is true; the others keep the record operands' values (the results alias them), so that a
// loop of steps that needs the record of its last step only does not store it at every step.
// Attributes: space_kind (0 free, 1 periodic box, 2 periodic sector), linear_spring (0: Luding's
//   hysteretic spring, 1: linear), absolute_normal (0: the Coulomb limit refers to the repulsive part,
//   1: to |f_n|).
//
// Threads: a member's used slots (up to its last active one; the list keeps its empty slots at the
// end) are cut into P parts of equal length in whole tiles, P = 4, 2 or 1, the most for which every
// part has at least kParticipantSlots, and so are its empty slots after them. Participant p evaluates
// part p and adds its forces into its own accumulator; the accumulators are summed in participant order at the
// end. The parts depend on the member's own operands only, and which thread runs a participant does not
// matter, so results are the same bits on every call, whatever the number of threads or the members
// beside it.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>
#include <mutex>
#include <type_traits>
#include <utility>
#include <vector>

#include "common.h"
#include "dual.h"

namespace ffi = xla::ffi;

namespace {

using namespace jdem_native;

constexpr int kParameterCount = 9;
constexpr int64_t kTileSlots = 32;
constexpr int64_t kParticipants = 4;  // the most participants of one member
constexpr int64_t kParticipantSlots = 2048;  // the fewest used slots of a part

enum Branch : int8_t { kNoContact = 0, kLoading = 1, kUnloading = 2, kLimit = 3, kAdhesive = 4 };

template <typename T>
struct Operands {
  const T* parameters;
  const T* space;
  const int32_t* pairs;
  const bool* active;
  const T* radius;
  const T* position;
  const T* velocity;
  const T* angular_velocity;
  const T* max_overlap;
  const T* spring;
  const bool* record;
  T* force;
  T* torque;
  T* overlap;
  T* normal_force;
  T* tangential_force;
  T* new_max_overlap;
  T* new_spring;
  int8_t* branch;
  T* largest_overlap;
  int64_t members;
  int64_t slots_per_member;
  int64_t particles_per_member;
  int64_t space_kind;
  bool linear_spring;
  bool absolute_normal;
};

template <typename T>
inline T dot(const T* a, const T* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

template <typename T>
inline void cross(const T* a, const T* b, T* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// jdem.safe_math.safe_norm
template <typename T>
inline T safe_norm(const T* v) {
  const T squared = dot(v, v);
  const bool is_zero = squared == T(0);
  const T root = sqrt(select(is_zero, T(1), squared));
  return select(is_zero, T(0), root);
}

// jdem.safe_math.safe_divide
template <typename T>
inline T safe_divide(T numerator, T denominator, T fallback) {
  const bool is_zero = denominator == T(0);
  const T quotient = numerator / select(is_zero, T(1), denominator);
  return select(is_zero, fallback, quotient);
}


// A tile of kTileSlots slots in structure-of-arrays form: the compute loop over it is straight-line
// arithmetic with selects, which the compiler vectorises across slots (SIMD lanes).
template <typename T>
struct Tile {
  using Values = Lanes<T, kTileSlots>;  // dual numbers as structure of arrays too (dual.h)
  using Scalars = Lanes<ScalarOf<T>, kTileSlots>;
  // inputs, gathered and seen from i (j's nearest image and frame)
  Values separation[3], velocity_i[3], velocity_j[3], angular_velocity_i[3], angular_velocity_j[3], spring[3];
  Values radius_i, radius_j, max_overlap;
  Scalars active;
  int64_t first[kTileSlots], second[kTileSlots];
  int turns[kTileSlots];
  // results
  Values force_on_i[3], torque_on_i[3], torque_on_j[3], tangential_force[3], new_spring[3];
  Values overlap, normal_force, new_max_overlap;
  Scalars branch;
};


template <typename T>
void load_tile(const Operands<T>& o, const SpaceImage<T>& space, int64_t member, int64_t begin, int64_t count,
               Tile<T>& t) {
  const int64_t n = o.particles_per_member, base = member * n;
  const T cosine = space.cosine, sine = space.sine;
  for (int64_t l = 0; l < kTileSlots; ++l) {
    const bool used = l < count;
    const int64_t slot = used ? begin + l : begin;
    const int64_t first = o.pairs[2 * slot], second = o.pairs[2 * slot + 1];
    t.first[l] = used ? first : n;
    t.second[l] = used ? second : n;
    const int64_t i = base + std::min(first, n - 1), j = base + std::min(second, n - 1);
    const T* xi = o.position + 3 * i;
    T image[3];
    const int turns = nearest_image(space, xi, o.position + 3 * j, image);
    t.turns[l] = turns;
    T vj[3], wj[3];
    rotate(o.velocity + 3 * j, turns, cosine, sine, vj);
    rotate(o.angular_velocity + 3 * j, turns, cosine, sine, wj);
    for (int k = 0; k < 3; ++k) {
      t.separation[k][l] = xi[k] - image[k];
      t.velocity_i[k][l] = o.velocity[3 * i + k];
      t.velocity_j[k][l] = vj[k];
      t.angular_velocity_i[k][l] = o.angular_velocity[3 * i + k];
      t.angular_velocity_j[k][l] = wj[k];
      t.spring[k][l] = used ? o.spring[3 * slot + k] : T(0);
    }
    t.radius_i[l] = o.radius[i];
    t.radius_j[l] = o.radius[j];
    t.active[l] = used && o.active[slot] ? 1 : 0;
    t.max_overlap[l] = used ? o.max_overlap[slot] : T(0);
  }
}

// The slots' results, and their forces and torques added onto i and j (j's rotated back into j's
// frame) in `force` and `torque`, (N, 3) accumulators of this member.
// The slot record (overlap, f_n, f_t, branch) only if `record`; returns the tile's largest overlap.
template <typename T>
T store_tile(const Tile<T>& t, const Operands<T>& o, const SpaceImage<T>& space, int64_t begin, int64_t count,
             bool record, T* force, T* torque) {
  const int64_t n = o.particles_per_member;
  const T cosine = space.cosine, sine = space.sine;
  T largest = T(-1);
  for (int64_t l = 0; l < count; ++l) {
    const int64_t slot = begin + l;
    T force_i[3], torque_i[3], torque_j[3];
    for (int k = 0; k < 3; ++k) {
      o.new_spring[3 * slot + k] = t.new_spring[k][l];
      force_i[k] = t.force_on_i[k][l];
      torque_i[k] = t.torque_on_i[k][l];
      torque_j[k] = t.torque_on_j[k][l];
    }
    o.new_max_overlap[slot] = t.new_max_overlap[l];
    largest = t.overlap[l] > largest ? t.overlap[l] : largest;
    if (record) {
      for (int k = 0; k < 3; ++k) o.tangential_force[3 * slot + k] = t.tangential_force[k][l];
      o.overlap[slot] = t.overlap[l];
      o.normal_force[slot] = t.normal_force[l];
      o.branch[slot] = static_cast<int8_t>(value_of(t.branch[l]));
    }
    const int64_t i = t.first[l], j = t.second[l];
    if (i < n) {  // scatter-add with mode="drop": the sentinel N of an empty slot adds nothing
      for (int k = 0; k < 3; ++k) force[3 * i + k] += force_i[k], torque[3 * i + k] += torque_i[k];
    }
    if (j < n) {
      const T minus_force[3] = {-force_i[0], -force_i[1], -force_i[2]};
      T force_j[3], torque_j_frame[3];
      rotate(minus_force, -t.turns[l], cosine, sine, force_j);
      rotate(torque_j, -t.turns[l], cosine, sine, torque_j_frame);
      for (int k = 0; k < 3; ++k) force[3 * j + k] += force_j[k], torque[3 * j + k] += torque_j_frame[k];
    }
  }
  return largest;
}

// True if no slot of [begin, begin + count) is active. The list keeps its empty slots (sentinel pairs,
// inactive) after the used ones, so about a third of the tiles, the list's headroom, are such tiles.
template <typename T>
inline bool none_active(const Operands<T>& o, int64_t begin, int64_t count) {
  bool any = false;
  for (int64_t l = 0; l < count; ++l) any |= o.active[begin + l];
  return !any;
}

// The results of inactive slots, what compute_tile gives them (no contact: overlap -1, all else
// zero), written without gathering or evaluating them (the slot record only if `record`); they add
// nothing to the particles.
template <typename T>
void store_empty_tile(const Operands<T>& o, int64_t begin, int64_t count, bool record) {
  std::fill(o.new_max_overlap + begin, o.new_max_overlap + begin + count, T(0));
  std::fill(o.new_spring + 3 * begin, o.new_spring + 3 * (begin + count), T(0));
  if (!record) return;
  std::fill(o.overlap + begin, o.overlap + begin + count, T(-1));
  std::fill(o.normal_force + begin, o.normal_force + begin + count, T(0));
  std::fill(o.tangential_force + 3 * begin, o.tangential_force + 3 * (begin + count), T(0));
  std::fill(o.branch + begin, o.branch + begin + count, int8_t(kNoContact));
}

// What the contact law gives one contact (ContactLaw.evaluate): all zero where not in contact.
template <typename T>
struct LawResult {
  T force_on_i[3], tangential_force[3], spring[3];
  T normal_force, max_overlap;
  ScalarOf<T> branch;  // a NormalBranch code
};

// ContactLaw.evaluate for one contact from its kinematics (jdem.contact.history.ContactKinematics:
// overlap, unit normal n, effective diameter, normal and tangential relative velocity) and history.
template <typename T, bool kLinearSpring, bool kAbsoluteNormal>
[[gnu::always_inline]] inline void contact_law(const T* p, T overlap, const T* n, T effective_diameter,
                                               T normal_velocity, const T* tangential_velocity, T old_max_overlap,
                                               const T* old_spring, LawResult<T>& r) {
  const T k1 = p[0], k2 = p[1], phi_f = p[2], kc = p[3], gamma_n = p[4], kt = p[5], gamma_t = p[6],
          mu = p[7], dt = p[8];
  const bool in_contact = overlap > T(0);
  // Normal spring (HystereticSpring.respond or LinearSpring.respond).
  using Code = ScalarOf<T>;  // the branch's code, without tangents
  T force, k_star, max_overlap;
  Code branch;
  if constexpr (kLinearSpring) {
    k_star = k1;
    force = k1 * overlap;
    max_overlap = select(overlap > old_max_overlap, overlap, old_max_overlap);
    branch = Code(kLimit);
  } else {
    const T delta_f = phi_f * effective_diameter;
    const T delta_star = safe_divide(k2 * delta_f, k2 - k1, infinity<T>());
    const bool is_new_maximum = overlap > old_max_overlap;
    max_overlap = select(is_new_maximum, select(overlap < delta_star, overlap, delta_star), old_max_overlap);
    const bool on_limit = max_overlap >= delta_star;
    k_star = select(on_limit, k2, k1 + (k2 - k1) * (k2 - k1) * max_overlap / (k2 * delta_f));
    const T force_free_overlap = (k_star - k1) / k_star * max_overlap;
    force = k_star * (overlap - force_free_overlap);
    branch = on_limit ? Code(kLimit) : (is_new_maximum ? Code(kLoading) : Code(kUnloading));
  }
  // Adhesive floor (LinearAdhesion.clamp).
  const T floor = -kc * overlap;
  const bool on_floor = force < floor;
  max_overlap = select(on_floor, safe_divide((k_star + kc) * overlap, k_star - k1, max_overlap), max_overlap);
  force = select(on_floor, floor, force);
  branch = on_floor ? Code(kAdhesive) : branch;
  // Dashpot, then the normal force the Coulomb limit refers to.
  const T normal_force = force + -gamma_n * normal_velocity;
  const T repulsive_part = normal_force - -kc * overlap;
  const T friction_normal_force =
      kAbsoluteNormal ? fabs(normal_force) : select(repulsive_part > T(0), repulsive_part, T(0));

  // Tangential spring (TangentialSpring.respond): project the old spring onto the tangent plane
  // keeping its length, advance it, and cap the force at the Coulomb limit.
  const T along_normal = dot(old_spring, n);
  T projected[3];
  #pragma GCC unroll 3
  for (int k = 0; k < 3; ++k) projected[k] = old_spring[k] - along_normal * n[k];
  const T rescale = safe_divide(safe_norm(old_spring), safe_norm(projected), T(0));
  T spring[3], trial[3];
  #pragma GCC unroll 3
  for (int k = 0; k < 3; ++k) {
    spring[k] = projected[k] * rescale + tangential_velocity[k] * dt;
    trial[k] = -kt * spring[k] - gamma_t * tangential_velocity[k];
  }
  const T coulomb_limit = mu * friction_normal_force;
  const T trial_magnitude = safe_norm(trial);
  const bool sliding = trial_magnitude > coulomb_limit;
  const T unit_scale = safe_divide(T(1), trial_magnitude, T(0));
  const T inverse_kt = safe_divide(T(1), kt, T(0));

  // Results, zero where not in contact.
  r.normal_force = select(in_contact, normal_force, T(0));
  #pragma GCC unroll 3
  for (int k = 0; k < 3; ++k) {
    const T sliding_force = coulomb_limit * (trial[k] * unit_scale);
    const T tangential_force = select(in_contact, select(sliding, sliding_force, trial[k]), T(0));
    const T sliding_spring = -(sliding_force + gamma_t * tangential_velocity[k]) * inverse_kt;
    r.tangential_force[k] = tangential_force;
    r.spring[k] = select(in_contact, select(sliding, sliding_spring, spring[k]), T(0));
    r.force_on_i[k] = r.normal_force * n[k] + tangential_force;
  }
  r.max_overlap = select(in_contact, max_overlap, T(0));
  r.branch = in_contact ? branch : Code(kNoContact);
}

// Calls body(std::bool_constant<linear_spring>, std::bool_constant<absolute_normal>): the law's two
// switches become template constants, so each of the four variants is compiled without branches on them.
template <typename Body>
void with_law_variant(bool linear_spring, bool absolute_normal, const Body& body) {
  if (linear_spring) {
    absolute_normal ? body(std::true_type{}, std::true_type{}) : body(std::true_type{}, std::false_type{});
  } else {
    absolute_normal ? body(std::false_type{}, std::true_type{}) : body(std::false_type{}, std::false_type{});
  }
}

template <typename T, bool kLinearSpring, bool kAbsoluteNormal>
void compute_tile(const T* p, Tile<T>& t) {
  for (int64_t l = 0; l < kTileSlots; ++l) {
    const T a_i = t.radius_i[l], a_j = t.radius_j[l];
    // Kinematics (sphere_sphere_kinematics): the unit normal from j to i, the overlap, the relative
    // velocity at the contact point split into normal and tangential parts.
    const T s[3] = {t.separation[0][l], t.separation[1][l], t.separation[2][l]};
    const T distance = safe_norm(s);
    const T inverse_distance = safe_divide(T(1), distance, T(0));
    const T n[3] = {s[0] * inverse_distance, s[1] * inverse_distance, s[2] * inverse_distance};
    const T touching_overlap = a_i + a_j - distance;
    const T effective_diameter = T(2) * a_i * a_j / (a_i + a_j);
    const T lever_i = a_i - T(0.5) * touching_overlap, lever_j = a_j - T(0.5) * touching_overlap;
    const T wi[3] = {t.angular_velocity_i[0][l], t.angular_velocity_i[1][l], t.angular_velocity_i[2][l]};
    const T wj[3] = {t.angular_velocity_j[0][l], t.angular_velocity_j[1][l], t.angular_velocity_j[2][l]};
    T spin_i[3], spin_j[3];
    cross(wi, n, spin_i);
    cross(wj, n, spin_j);
    T relative[3];
    #pragma GCC unroll 3
    for (int k = 0; k < 3; ++k) {
      relative[k] = T(t.velocity_i[k][l]) - T(t.velocity_j[k][l]) - lever_i * spin_i[k] - lever_j * spin_j[k];
    }
    const T normal_velocity = dot(relative, n);
    T tangential_velocity[3];
    #pragma GCC unroll 3
    for (int k = 0; k < 3; ++k) tangential_velocity[k] = relative[k] - normal_velocity * n[k];
    // ContactKinematics.only_where: an empty slot has no overlap.
    const T overlap = select(t.active[l] != 0, touching_overlap, T(-1));
    const T old_spring[3] = {t.spring[0][l], t.spring[1][l], t.spring[2][l]};
    LawResult<T> r;
    contact_law<T, kLinearSpring, kAbsoluteNormal>(p, overlap, n, effective_diameter, normal_velocity,
                                                   tangential_velocity, t.max_overlap[l], old_spring, r);
    // The torques (contact_torque).
    T moment[3];
    cross(n, r.force_on_i, moment);
    const T arm_i = -(a_i - T(0.5) * overlap), arm_j = -(a_j - T(0.5) * overlap);
    #pragma GCC unroll 3
    for (int k = 0; k < 3; ++k) {
      t.tangential_force[k][l] = r.tangential_force[k];
      t.new_spring[k][l] = r.spring[k];
      t.force_on_i[k][l] = r.force_on_i[k];
      t.torque_on_i[k][l] = arm_i * moment[k];
      t.torque_on_j[k][l] = arm_j * moment[k];
    }
    t.overlap[l] = overlap;
    t.normal_force[l] = r.normal_force;
    t.new_max_overlap[l] = r.max_overlap;
    t.branch[l] = r.branch;
  }
}

// How a member's slots are shared: `used`, the slots up to its last active one, and its participants.
struct Partition {
  int64_t used;
  int64_t participants;
};

template <typename T>
Partition partition_of(const Operands<T>& o, int64_t member) {
  const bool* active = o.active + member * o.slots_per_member;
  int64_t used = o.slots_per_member;
  while (used > 0 && !active[used - 1]) --used;
  const int64_t parts = used / kParticipantSlots;  // 1, 2 or 4: as many as a pool of 2 or 4 threads shares evenly
  return {used, parts >= kParticipants ? kParticipants : (parts >= 2 ? 2 : 1)};
}

// Part `part` of `parts` of [0, count) in whole tiles (the last one may be short): [first, last).
inline std::pair<int64_t, int64_t> part_of(int64_t count, int64_t part, int64_t parts) {
  const int64_t tiles = (count + kTileSlots - 1) / kTileSlots;
  return {std::min(count, tiles * part / parts * kTileSlots), std::min(count, tiles * (part + 1) / parts * kTileSlots)};
}

// Participant `participant` of one member: its part of the used slots, then its part of the empty ones.
// Returns the largest overlap of its slots (-1 if none is active).
template <typename T, bool kLinearSpring, bool kAbsoluteNormal>
T run_participant_as(const Operands<T>& o, int64_t member, Partition partition, int64_t participant, T* force,
                     T* torque) {
  const int64_t origin = member * o.slots_per_member;
  const T* parameters = o.parameters + member * kParameterCount;
  const SpaceImage<T> space(o.space_kind, o.space + member * kSpaceParameterCount);
  const bool record = o.record[member];
  T largest = T(-1);
  Tile<T> tile;
  const auto [begin, end] = part_of(partition.used, participant, partition.participants);
  for (int64_t first = origin + begin; first < origin + end; first += kTileSlots) {
    const int64_t count = std::min(kTileSlots, origin + end - first);
    if (none_active(o, first, count)) {
      store_empty_tile(o, first, count, record);
      continue;
    }
    load_tile(o, space, member, first, count, tile);
    compute_tile<T, kLinearSpring, kAbsoluteNormal>(parameters, tile);
    const T tile_largest = store_tile(tile, o, space, first, count, record, force, torque);
    largest = tile_largest > largest ? tile_largest : largest;
  }
  const auto [empty_begin, empty_end] = part_of(o.slots_per_member - partition.used, participant, partition.participants);
  store_empty_tile(o, origin + partition.used + empty_begin, empty_end - empty_begin, record);
  return largest;
}

template <typename T>
T run_participant(const Operands<T>& o, int64_t member, Partition partition, int64_t participant, T* force,
                  T* torque) {
  T largest = T(-1);
  with_law_variant(o.linear_spring, o.absolute_normal, [&](auto linear_spring, auto absolute_normal) {
    largest = run_participant_as<T, decltype(linear_spring)::value, decltype(absolute_normal)::value>(
        o, member, partition, participant, force, torque);
  });
  return largest;
}


// The accumulators of participants 1 .. P-1, (members, P - 1, 2, N, 3), kept from one call to the next (a
// buffer allocated, zeroed and freed at every step cost a step's page faults whenever the allocator returned it
// to the system: docs/performance.md). A call takes a buffer from the pool (or a new one) and gives it back at
// its end, so there are as many buffers as calls ever ran at once (one per device running a step), each grown
// to the largest need it met. A buffer in the pool is all zeros: a new one, or what grows it, is zeroed, and the
// final sum of a call zeroes every element it reads (in the same pass, so no pass of its own zeroes them).
template <typename T>
class ScratchPool {
 public:
  class Lease {
   public:
    Lease(ScratchPool& pool, size_t size) : pool_(pool), buffer_(pool.take()) {
      if (buffer_.size() < size) buffer_.resize(size);
    }
    ~Lease() { pool_.give(std::move(buffer_)); }
    Lease(const Lease&) = delete;
    Lease& operator=(const Lease&) = delete;
    T* data() { return buffer_.data(); }

   private:
    ScratchPool& pool_;
    std::vector<T> buffer_;
  };

 private:
  std::vector<T> take() {
    std::lock_guard<std::mutex> lock(mutex_);
    if (free_.empty()) return {};
    std::vector<T> buffer = std::move(free_.back());
    free_.pop_back();
    return buffer;
  }
  void give(std::vector<T> buffer) {
    std::lock_guard<std::mutex> lock(mutex_);
    free_.push_back(std::move(buffer));
  }

  std::mutex mutex_;
  std::vector<std::vector<T>> free_;
};

template <typename T>
ScratchPool<T>& accumulator_pool() {
  static ScratchPool<T> pool;
  return pool;
}

constexpr int64_t kSumChunk = 16384;  // accumulator elements per work item of the final sum

// Work items (member, participant) for participants 0 .. P_max - 1 of every member, those beyond a member's own
// P doing nothing; participant 0 adds into the results, which it zeroes first, p > 0 into its own scratch, zero
// already (ScratchPool). Then the scratch accumulators are summed into the results in participant order, in
// work items of kSumChunk elements, and left zero for the next call.
template <typename T>
void evaluate_all(ffi::ThreadPool& pool, const Operands<T>& o) {
  const int64_t n3 = 3 * o.particles_per_member;
  std::vector<Partition> partitions(static_cast<size_t>(o.members));
  int64_t most_participants = 1;
  for (int64_t member = 0; member < o.members; ++member) {
    partitions[member] = partition_of(o, member);
    most_participants = std::max(most_participants, partitions[member].participants);
  }
  typename ScratchPool<T>::Lease lease(accumulator_pool<T>(),
                                       static_cast<size_t>(o.members * (most_participants - 1) * 2 * n3));
  T* partial = lease.data();
  auto accumulators = [&o, partial, most_participants, n3](int64_t member, int64_t participant) {
    if (participant == 0) return std::make_pair(o.force + member * n3, o.torque + member * n3);
    T* base = partial + ((member * (most_participants - 1) + participant - 1) * 2) * n3;
    return std::make_pair(base, base + n3);
  };
  std::vector<T> largest(static_cast<size_t>(o.members * most_participants), T(-1));
  run_items(pool, o.members * most_participants,
            [n3, most_participants, &o, &partitions, &accumulators, &largest](int64_t item) {
              const int64_t member = item / most_participants, participant = item % most_participants;
              if (participant >= partitions[member].participants) return;
              auto [force, torque] = accumulators(member, participant);
              if (participant == 0) {
                std::fill(force, force + n3, T(0));
                std::fill(torque, torque + n3, T(0));
              }
              largest[item] = run_participant(o, member, partitions[member], participant, force, torque);
            });
  for (int64_t member = 0; member < o.members; ++member) {
    const auto member_largest = largest.begin() + member * most_participants;
    o.largest_overlap[member] = *std::max_element(member_largest, member_largest + most_participants);
  }
  if (most_participants == 1) return;
  const int64_t chunks = (n3 + kSumChunk - 1) / kSumChunk;
  run_items(pool, o.members * chunks, [n3, chunks, &o, &partitions, &accumulators](int64_t item) {
    const int64_t member = item / chunks, begin = (item % chunks) * kSumChunk, end = std::min(n3, begin + kSumChunk);
    T* total_force = o.force + member * n3;
    T* total_torque = o.torque + member * n3;
    for (int64_t participant = 1; participant < partitions[member].participants; ++participant) {
      auto [force, torque] = accumulators(member, participant);
      for (int64_t k = begin; k < end; ++k) {
        total_force[k] += force[k], total_torque[k] += torque[k];
        force[k] = T(0), torque[k] = T(0);
      }
    }
  });
}

// A floating operand as an array of T: kValuesPer<T> values an element (a dual number's value and tangents).
template <typename T>
inline T* data_of(const ffi::AnyBuffer& buffer) {
  return reinterpret_cast<T*>(buffer.untyped_data());
}

template <typename T>
inline int64_t count_of(const ffi::AnyBuffer& buffer) {
  return static_cast<int64_t>(buffer.element_count()) / kValuesPer<T>;
}

// True if every buffer holds ScalarOf<T> values, a whole number of T.
template <typename T>
bool whole_values(std::initializer_list<const ffi::AnyBuffer*> buffers) {
  constexpr ffi::DataType type = std::is_same_v<ScalarOf<T>, double> ? ffi::DataType::F64 : ffi::DataType::F32;
  for (const ffi::AnyBuffer* buffer : buffers) {
    if (buffer->element_type() != type || buffer->element_count() % kValuesPer<T> != 0) return false;
  }
  return true;
}

template <typename T>
ffi::Error run(ffi::ThreadPool& pool, ffi::AnyBuffer parameters, ffi::AnyBuffer space, ffi::AnyBuffer pairs,
               ffi::AnyBuffer active, ffi::AnyBuffer radius, ffi::AnyBuffer position, ffi::AnyBuffer velocity,
               ffi::AnyBuffer angular_velocity, ffi::AnyBuffer max_overlap, ffi::AnyBuffer spring,
               ffi::AnyBuffer record, ffi::Result<ffi::AnyBuffer> force, ffi::Result<ffi::AnyBuffer> torque,
               ffi::Result<ffi::AnyBuffer> overlap, ffi::Result<ffi::AnyBuffer> normal_force,
               ffi::Result<ffi::AnyBuffer> tangential_force, ffi::Result<ffi::AnyBuffer> new_max_overlap,
               ffi::Result<ffi::AnyBuffer> new_spring, ffi::Result<ffi::AnyBuffer> branch,
               ffi::Result<ffi::AnyBuffer> largest_overlap, int64_t space_kind, int64_t linear_spring,
               int64_t absolute_normal) {
  const int64_t members = count_of<T>(parameters) / kParameterCount;
  const int64_t slots = active.element_count(), particles = count_of<T>(radius);
  const bool whole = whole_values<T>({&parameters, &space, &radius, &position, &velocity, &angular_velocity, &max_overlap,
                                      &spring, &*force, &*torque, &*overlap, &*normal_force, &*tangential_force,
                                      &*new_max_overlap, &*new_spring, &*largest_overlap});
  const bool consistent = whole && count_of<T>(parameters) == members * kParameterCount && members > 0 &&
                          count_of<T>(space) == members * kSpaceParameterCount && slots % members == 0 &&
                          particles % members == 0 && particles > 0 && pairs.element_count() == 2 * slots &&
                          count_of<T>(position) == 3 * particles && count_of<T>(spring) == 3 * slots &&
                          count_of<T>(*force) == 3 * particles && count_of<T>(*new_spring) == 3 * slots &&
                          pairs.element_type() == ffi::DataType::S32 && active.element_type() == ffi::DataType::PRED &&
                          branch->element_type() == ffi::DataType::S8 && record.element_count() == members &&
                          record.element_type() == ffi::DataType::PRED && count_of<T>(*largest_overlap) == members &&
                          space_kind >= 0 && space_kind <= 2;
  if (!consistent) return ffi::Error::InvalidArgument("jdem pair pass: inconsistent operand shapes or types");
  Operands<T> o{data_of<T>(parameters),
                data_of<T>(space),
                pairs.typed_data<int32_t>(),
                active.typed_data<bool>(),
                data_of<T>(radius),
                data_of<T>(position),
                data_of<T>(velocity),
                data_of<T>(angular_velocity),
                data_of<T>(max_overlap),
                data_of<T>(spring),
                record.typed_data<bool>(),
                data_of<T>(*force),
                data_of<T>(*torque),
                data_of<T>(*overlap),
                data_of<T>(*normal_force),
                data_of<T>(*tangential_force),
                data_of<T>(*new_max_overlap),
                data_of<T>(*new_spring),
                branch->typed_data<int8_t>(),
                data_of<T>(*largest_overlap),
                members,
                slots / members,
                particles / members,
                space_kind,
                linear_spring != 0,
                absolute_normal != 0};
  evaluate_all(pool, o);
  return ffi::Error::Success();
}


ffi::Error dispatch(ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer space, ffi::AnyBuffer pairs,
                    ffi::AnyBuffer active, ffi::AnyBuffer radius, ffi::AnyBuffer position, ffi::AnyBuffer velocity,
                    ffi::AnyBuffer angular_velocity, ffi::AnyBuffer max_overlap, ffi::AnyBuffer spring,
                    ffi::AnyBuffer record, ffi::AnyBuffer, ffi::AnyBuffer, ffi::AnyBuffer, ffi::AnyBuffer,
                    ffi::Result<ffi::AnyBuffer> force, ffi::Result<ffi::AnyBuffer> torque,
                    ffi::Result<ffi::AnyBuffer> overlap, ffi::Result<ffi::AnyBuffer> normal_force,
                    ffi::Result<ffi::AnyBuffer> tangential_force, ffi::Result<ffi::AnyBuffer> new_max_overlap,
                    ffi::Result<ffi::AnyBuffer> new_spring, ffi::Result<ffi::AnyBuffer> branch,
                    ffi::Result<ffi::AnyBuffer> largest_overlap, int64_t space_kind, int64_t linear_spring,
                    int64_t absolute_normal) {
  // The four unnamed operands are the slot record, aliased to the results of the same names: not read.
  return with_float_type(parameters.element_type(), "jdem pair pass", [&](auto zero) {
    return run<decltype(zero)>(pool, parameters, space, pairs, active, radius, position, velocity, angular_velocity,
                               max_overlap, spring, record, force, torque, overlap, normal_force, tangential_force,
                               new_max_overlap, new_spring, branch, largest_overlap, space_kind, linear_spring,
                               absolute_normal);
  });
}

// ---------------------------------------------------------------------------------------------
// Sphere-wall contacts: every particle against all of the cell's analytic walls in one pass
// (JdemWallsPass). What jdem.simulate.pair_pass.reference_walls_pass does, wall after wall: the
// wall's distance, normal and surface velocity at the particle (PlaneWall.contact,
// CylinderWall.contact), sphere_wall_kinematics, the mask of fixed particles, ContactLaw.evaluate and
// contact_torque; the forces and torques summed over the walls in wall order, and the sums over the
// particles that the step needs (each wall's force, the axial moments of the moving and of the resting
// surfaces, the largest overlap). XLA would run the walls' geometry and sums as some twenty passes
// over the particles, each with its intermediates in memory (docs/performance.md, eighth pass); here
// a particle stays in registers, and one that cannot touch a wall (most of them: a cell's walls are
// lined with glued grains) costs a comparison per wall (`may_touch`), neither the geometry nor the law.
//
// Operands (B members of N particles, W walls):
//   parameters (B, 9) as above; walls (B, W, kWallParameterCount), each wall as
//     jdem.simulate.native_library.walls_operand gives it: kind (kPlane, kCylinderInside,
//     kCylinderOutside), point (3), normal (3) of a plane, radius of a cylinder, rotation rate about z,
//     the radius from which a plane's surface rotates;
//   active (B, N) bool, radius (B, N), position, velocity, angular_velocity (B, N, 3);
//   then the walls' histories: W max_overlap (B, N), then W tangential_spring (B, N, 3).
// Results: force, torque (B, N, 3) on the particles (summed over the walls); force_by_wall (B, W, 3);
//   moving_moment, resting_moment (B,): the sums over particles and walls of (x × F)_z + T_z from
//   surfaces that move at the contact and that rest; largest_overlap (B,): the largest overlap a − d > 0
//   of any wall contact (0 if none touches); then the walls' new histories, W max_overlap (B, N) and W
//   tangential_spring (B, N, 3), aliased to the old ones (each particle's is read before it is
//   written; a history that was zero and stays zero is not written again when the result is the
//   operand itself).
// Threads: blocks of kWallBlockParticles particles; each block sums its particles in order into its
// own partial sums, which are added in block order at the end, so the bits do not depend on the threads.

constexpr int64_t kWallParameterCount = 10;
constexpr int64_t kWallBlockParticles = 2048;
enum WallKind : int64_t { kPlane = 0, kCylinderInside = 1, kCylinderOutside = 2 };

template <typename T>
struct WallGeometry {
  int64_t kind;
  T point[3], normal[3];
  T radius, rotation, rotating_beyond;

  explicit WallGeometry(const T* w)
      : kind(static_cast<int64_t>(value_of(w[0]))), point{w[1], w[2], w[3]}, normal{w[4], w[5], w[6]}, radius(w[7]),
        rotation(w[8]), rotating_beyond(w[9]) {}
};

// The wall's `contact` at x: the distance from the surface, the unit normal towards the particle and
// the surface's velocity at the foot of x on it.
template <typename T>
inline void wall_contact(const WallGeometry<T>& w, const T* x, T& distance, T* normal, T* surface_velocity) {
  T foot[3];
  if (w.kind == kPlane) {
    const T offset[3] = {x[0] - w.point[0], x[1] - w.point[1], x[2] - w.point[2]};
    distance = dot(offset, w.normal);
    for (int k = 0; k < 3; ++k) normal[k] = w.normal[k], foot[k] = x[k] - distance * w.normal[k];
    if (!(hypot(foot[0], foot[1]) >= w.rotating_beyond)) {
      surface_velocity[0] = surface_velocity[1] = surface_velocity[2] = T(0);
      return;
    }
  } else {
    const T radial[3] = {x[0], x[1], T(0)};
    const T axis_distance = safe_norm(radial);
    const T inverse = safe_divide(T(1), axis_distance, T(0));
    const T outward[3] = {radial[0] * inverse, radial[1] * inverse, radial[2] * inverse};
    const bool inside = w.kind == kCylinderInside;
    distance = inside ? w.radius - axis_distance : axis_distance - w.radius;
    for (int k = 0; k < 3; ++k) normal[k] = inside ? -outward[k] : outward[k];
    foot[0] = w.radius * outward[0], foot[1] = w.radius * outward[1], foot[2] = w.radius * outward[2] + x[2];
  }
  surface_velocity[0] = w.rotation * -foot[1];
  surface_velocity[1] = w.rotation * foot[0];
  surface_velocity[2] = w.rotation * T(0);
}

// False if a particle of radius a at x (x² + y² = axis_distance_squared) does not touch the wall: the test
// that spares most particles the geometry of `wall_contact` (a square root, a division, a hypot). For a
// plane a − d > 0 with d as `wall_contact` takes it (the compiler may round the two differently, so a
// contact whose overlap is within round-off of zero, whose force is of order k 10⁻¹⁶ a, may be missed); for
// a cylinder a comparison of squares with a margin of 16 ulps in the contact's favour, so that every
// particle with a − d > 0 passes it and the test that decides is `wall_contact`'s.
template <typename T>
inline bool may_touch(const WallGeometry<T>& w, const T* x, T a, T axis_distance_squared) {
  const T margin = T(16 * std::numeric_limits<ScalarOf<T>>::epsilon());
  if (w.kind == kPlane) {
    const T offset[3] = {x[0] - w.point[0], x[1] - w.point[1], x[2] - w.point[2]};
    return a - dot(offset, w.normal) > T(0);
  }
  if (w.kind == kCylinderInside) {  // a − (R − r) > 0: r > R − a
    const T nearest = w.radius - a;
    return nearest <= T(0) || axis_distance_squared > nearest * nearest * (T(1) - margin);
  }
  const T farthest = w.radius + a;  // a − (r − R) > 0: r < R + a
  return axis_distance_squared < farthest * farthest * (T(1) + margin);
}

template <typename T>
struct WallsOperands {
  const T* parameters;
  const T* walls;
  const bool* active;
  const T* radius;
  const T* position;
  const T* velocity;
  const T* angular_velocity;
  std::vector<const T*> max_overlap, spring;  // per wall
  T* force;
  T* torque;
  T* force_by_wall;
  T* moving_moment;
  T* resting_moment;
  T* largest_overlap;
  std::vector<T*> new_max_overlap, new_spring;  // per wall
  int64_t members, walls_per_member, particles_per_member;
  bool linear_spring, absolute_normal;
};

// One block's sums over its particles: each wall's force (3 W), the moving and resting moments, the
// largest overlap.
template <typename T>
struct WallSums {
  std::vector<T> force_by_wall;
  T moving_moment = T(0), resting_moment = T(0), largest_overlap = T(0);
};

// Particles [begin, end) of member `member`: their results, and the block's sums in `sums`.
template <typename T, bool kLinearSpring, bool kAbsoluteNormal>
void run_walls_block_as(const WallsOperands<T>& o, int64_t member, int64_t begin, int64_t end, WallSums<T>& sums) {
  const int64_t walls = o.walls_per_member;
  const T* p = o.parameters + member * kParameterCount;
  std::vector<WallGeometry<T>> geometry;
  std::vector<char> in_place;  // per wall: are the new histories the old ones' buffers (aliased)?
  for (int64_t w = 0; w < walls; ++w) {
    geometry.emplace_back(o.walls + (member * walls + w) * kWallParameterCount);
    in_place.push_back(o.new_spring[w] == o.spring[w] && o.new_max_overlap[w] == o.max_overlap[w]);
  }
  sums.force_by_wall.assign(3 * walls, T(0));
  for (int64_t i = begin; i < end; ++i) {
    const T a = o.radius[i];
    const T* x = o.position + 3 * i;
    const bool active = o.active[i];
    const T axis_distance_squared = x[0] * x[0] + x[1] * x[1];
    T force[3] = {T(0), T(0), T(0)}, torque[3] = {T(0), T(0), T(0)};
    for (int64_t w = 0; w < walls; ++w) {
      T distance = T(0), n[3], surface_velocity[3];
      // A fixed particle has no wall contact (ContactKinematics.only_where).
      const bool candidate = active && may_touch(geometry[w], x, a, axis_distance_squared);
      if (candidate) wall_contact(geometry[w], x, distance, n, surface_velocity);
      const T overlap = a - distance;
      T* new_max_overlap = o.new_max_overlap[w] + i;
      T* new_spring = o.new_spring[w] + 3 * i;
      if (!candidate || !(overlap > T(0))) {  // what the law gives: no force or torque, a reset history
        if (!in_place[w] || *new_max_overlap != T(0) || new_spring[0] != T(0) || new_spring[1] != T(0) ||
            new_spring[2] != T(0)) {
          *new_max_overlap = T(0);
          new_spring[0] = new_spring[1] = new_spring[2] = T(0);
        }
        continue;
      }
      sums.largest_overlap = overlap > sums.largest_overlap ? overlap : sums.largest_overlap;
      // Kinematics (sphere_wall_kinematics): the relative velocity at the contact point (lever a − δ/2)
      // split into normal and tangential parts.
      const T lever = a - T(0.5) * overlap;
      const T* v = o.velocity + 3 * i;
      const T* omega = o.angular_velocity + 3 * i;
      T spin[3];
      cross(omega, n, spin);
      T relative[3];
      #pragma GCC unroll 3
      for (int k = 0; k < 3; ++k) relative[k] = v[k] - lever * spin[k] - surface_velocity[k];
      const T normal_velocity = dot(relative, n);
      T tangential_velocity[3];
      #pragma GCC unroll 3
      for (int k = 0; k < 3; ++k) tangential_velocity[k] = relative[k] - normal_velocity * n[k];
      const T old_spring[3] = {o.spring[w][3 * i], o.spring[w][3 * i + 1], o.spring[w][3 * i + 2]};
      LawResult<T> r;
      contact_law<T, kLinearSpring, kAbsoluteNormal>(p, overlap, n, T(2) * a, normal_velocity, tangential_velocity,
                                                     o.max_overlap[w][i], old_spring, r);
      T moment[3];
      cross(n, r.force_on_i, moment);
      T wall_torque[3];  // contact_torque: −(a − δ/2) n × F
      #pragma GCC unroll 3
      for (int k = 0; k < 3; ++k) {
        wall_torque[k] = -lever * moment[k];
        force[k] += r.force_on_i[k];
        torque[k] += wall_torque[k];
        sums.force_by_wall[3 * w + k] += r.force_on_i[k];
        new_spring[k] = r.spring[k];
      }
      *new_max_overlap = r.max_overlap;
      // The axial moment about z (jdem.contact.geometry.axial_moment_Nm), to the moving or the resting surface.
      const T axial = x[0] * r.force_on_i[1] - x[1] * r.force_on_i[0] + wall_torque[2];
      const bool moving = surface_velocity[0] != T(0) || surface_velocity[1] != T(0) || surface_velocity[2] != T(0);
      (moving ? sums.moving_moment : sums.resting_moment) += axial;
    }
    for (int k = 0; k < 3; ++k) o.force[3 * i + k] = force[k], o.torque[3 * i + k] = torque[k];
  }
}

template <typename T>
ffi::Error run_walls(ffi::ThreadPool& pool, ffi::AnyBuffer parameters, ffi::AnyBuffer walls, ffi::AnyBuffer active,
                     ffi::AnyBuffer radius, ffi::AnyBuffer position, ffi::AnyBuffer velocity,
                     ffi::AnyBuffer angular_velocity, ffi::RemainingArgs histories, ffi::Result<ffi::AnyBuffer> force,
                     ffi::Result<ffi::AnyBuffer> torque, ffi::Result<ffi::AnyBuffer> force_by_wall,
                     ffi::Result<ffi::AnyBuffer> moving_moment, ffi::Result<ffi::AnyBuffer> resting_moment,
                     ffi::Result<ffi::AnyBuffer> largest_overlap, ffi::RemainingRets new_histories,
                     int64_t linear_spring, int64_t absolute_normal) {
  const int64_t members = count_of<T>(parameters) / kParameterCount;
  const int64_t particles = count_of<T>(radius);
  const int64_t wall_values = count_of<T>(walls);
  const int64_t walls_per_member = members > 0 ? wall_values / (members * kWallParameterCount) : 0;
  const bool whole = whole_values<T>({&parameters, &walls, &radius, &position, &velocity, &angular_velocity, &*force,
                                      &*torque, &*force_by_wall, &*moving_moment, &*resting_moment, &*largest_overlap});
  bool consistent = whole && count_of<T>(parameters) == members * kParameterCount && members > 0 &&
                    particles % members == 0 && particles > 0 && walls_per_member > 0 &&
                    wall_values == members * walls_per_member * kWallParameterCount &&
                    active.element_count() == particles && active.element_type() == ffi::DataType::PRED &&
                    count_of<T>(position) == 3 * particles && count_of<T>(velocity) == 3 * particles &&
                    count_of<T>(angular_velocity) == 3 * particles && count_of<T>(*force) == 3 * particles &&
                    count_of<T>(*torque) == 3 * particles &&
                    histories.size() == static_cast<size_t>(2 * walls_per_member) &&
                    new_histories.size() == static_cast<size_t>(2 * walls_per_member) &&
                    count_of<T>(*force_by_wall) == 3 * members * walls_per_member &&
                    count_of<T>(*moving_moment) == members && count_of<T>(*resting_moment) == members &&
                    count_of<T>(*largest_overlap) == members;
  WallsOperands<T> o{data_of<T>(parameters), data_of<T>(walls), active.typed_data<bool>(),
                     data_of<T>(radius), data_of<T>(position), data_of<T>(velocity),
                     data_of<T>(angular_velocity), {}, {}, data_of<T>(*force), data_of<T>(*torque),
                     data_of<T>(*force_by_wall), data_of<T>(*moving_moment), data_of<T>(*resting_moment),
                     data_of<T>(*largest_overlap), {}, {}, members, walls_per_member, particles / members,
                     linear_spring != 0, absolute_normal != 0};
  for (int64_t h = 0; consistent && h < 2 * walls_per_member; ++h) {
    const auto old_history = histories.get<ffi::AnyBuffer>(h);
    auto new_history = new_histories.get<ffi::AnyBuffer>(h);
    const int64_t width = h < walls_per_member ? 1 : 3;
    consistent = old_history.has_value() && new_history.has_value() && whole_values<T>({&*old_history}) &&
                 count_of<T>(*old_history) == width * particles;
    if (!consistent) break;
    ffi::Result<ffi::AnyBuffer> result = *new_history;
    consistent = whole_values<T>({&*result}) && count_of<T>(*result) == width * particles;
    if (!consistent) break;
    (h < walls_per_member ? o.max_overlap : o.spring).push_back(data_of<T>(*old_history));
    (h < walls_per_member ? o.new_max_overlap : o.new_spring).push_back(data_of<T>(*result));
  }
  if (!consistent) return ffi::Error::InvalidArgument("jdem walls pass: inconsistent operand shapes or types");
  const int64_t per_member = o.particles_per_member;
  const int64_t blocks = (per_member + kWallBlockParticles - 1) / kWallBlockParticles;
  std::vector<WallSums<T>> sums(members * blocks);
  run_items(pool, members * blocks, [&o, &sums, per_member, blocks](int64_t item) {
    const int64_t member = item / blocks, block = item % blocks;
    const int64_t begin = member * per_member + block * kWallBlockParticles;
    const int64_t end = std::min((member + 1) * per_member, begin + kWallBlockParticles);
    with_law_variant(o.linear_spring, o.absolute_normal, [&](auto linear_spring, auto absolute_normal) {
      run_walls_block_as<T, decltype(linear_spring)::value, decltype(absolute_normal)::value>(o, member, begin, end,
                                                                                                 sums[item]);
    });
  });
  const int64_t walls_values = 3 * walls_per_member;
  for (int64_t member = 0; member < members; ++member) {
    T* member_force = o.force_by_wall + member * walls_values;
    std::fill(member_force, member_force + walls_values, T(0));
    T moving = T(0), resting = T(0), largest = T(0);
    for (int64_t block = 0; block < blocks; ++block) {
      const WallSums<T>& s = sums[member * blocks + block];
      for (int64_t k = 0; k < walls_values; ++k) member_force[k] += s.force_by_wall[k];
      moving += s.moving_moment, resting += s.resting_moment;
      largest = s.largest_overlap > largest ? s.largest_overlap : largest;
    }
    o.moving_moment[member] = moving, o.resting_moment[member] = resting, o.largest_overlap[member] = largest;
  }
  return ffi::Error::Success();
}

ffi::Error dispatch_walls(ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer walls, ffi::AnyBuffer active,
                          ffi::AnyBuffer radius, ffi::AnyBuffer position, ffi::AnyBuffer velocity,
                          ffi::AnyBuffer angular_velocity, ffi::RemainingArgs histories,
                          ffi::Result<ffi::AnyBuffer> force, ffi::Result<ffi::AnyBuffer> torque,
                          ffi::Result<ffi::AnyBuffer> force_by_wall, ffi::Result<ffi::AnyBuffer> moving_moment,
                          ffi::Result<ffi::AnyBuffer> resting_moment, ffi::Result<ffi::AnyBuffer> largest_overlap,
                          ffi::RemainingRets new_histories, int64_t linear_spring, int64_t absolute_normal) {
  return with_float_type(parameters.element_type(), "jdem walls pass", [&](auto zero) {
    return run_walls<decltype(zero)>(pool, parameters, walls, active, radius, position, velocity, angular_velocity,
                                     histories, force, torque, force_by_wall, moving_moment, resting_moment,
                                     largest_overlap, new_histories, linear_spring, absolute_normal);
  });
}

// ---------------------------------------------------------------------------------------------
// Tangent passes (JdemPairPassTangents, JdemWallsPassTangents): the same passes on dual numbers
// (dual.h), each float64 operand and result with a last axis of 1 + K, its value and K tangents
// (attribute tangent_count = K, 1 or 2): the pass's results and their directional
// derivatives along the operands' K tangents, in one pass (jdem.simulate.pair_pass's forward mode).

// body(Dual<double, K>{}) for tangent_count = K in {1, 2} (more tangents take several passes); any other count,
// or float32 (derivatives are taken in float64), is an error.
template <typename Body>
ffi::Error with_dual_type(ffi::DataType type, int64_t tangent_count, const char* pass, const Body& body) {
  if (type != ffi::DataType::F64) return ffi::Error::InvalidArgument(std::string(pass) + ": float64 operands only");
  switch (tangent_count) {
    case 1:
      return body(Dual<double, 1>{});
    case 2:
      return body(Dual<double, 2>{});
    default:
      return ffi::Error::InvalidArgument(std::string(pass) + ": tangent_count must be 1 or 2");
  }
}

ffi::Error dispatch_tangents(ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer space, ffi::AnyBuffer pairs,
                             ffi::AnyBuffer active, ffi::AnyBuffer radius, ffi::AnyBuffer position,
                             ffi::AnyBuffer velocity, ffi::AnyBuffer angular_velocity, ffi::AnyBuffer max_overlap,
                             ffi::AnyBuffer spring, ffi::AnyBuffer record, ffi::AnyBuffer, ffi::AnyBuffer,
                             ffi::AnyBuffer, ffi::AnyBuffer, ffi::Result<ffi::AnyBuffer> force,
                             ffi::Result<ffi::AnyBuffer> torque, ffi::Result<ffi::AnyBuffer> overlap,
                             ffi::Result<ffi::AnyBuffer> normal_force, ffi::Result<ffi::AnyBuffer> tangential_force,
                             ffi::Result<ffi::AnyBuffer> new_max_overlap, ffi::Result<ffi::AnyBuffer> new_spring,
                             ffi::Result<ffi::AnyBuffer> branch, ffi::Result<ffi::AnyBuffer> largest_overlap,
                             int64_t space_kind, int64_t linear_spring, int64_t absolute_normal,
                             int64_t tangent_count) {
  return with_dual_type(parameters.element_type(), tangent_count, "jdem pair tangent pass", [&](auto zero) {
    return run<decltype(zero)>(pool, parameters, space, pairs, active, radius, position, velocity, angular_velocity,
                               max_overlap, spring, record, force, torque, overlap, normal_force, tangential_force,
                               new_max_overlap, new_spring, branch, largest_overlap, space_kind, linear_spring,
                               absolute_normal);
  });
}

ffi::Error dispatch_walls_tangents(ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer walls,
                                   ffi::AnyBuffer active, ffi::AnyBuffer radius, ffi::AnyBuffer position,
                                   ffi::AnyBuffer velocity, ffi::AnyBuffer angular_velocity,
                                   ffi::RemainingArgs histories, ffi::Result<ffi::AnyBuffer> force,
                                   ffi::Result<ffi::AnyBuffer> torque, ffi::Result<ffi::AnyBuffer> force_by_wall,
                                   ffi::Result<ffi::AnyBuffer> moving_moment,
                                   ffi::Result<ffi::AnyBuffer> resting_moment,
                                   ffi::Result<ffi::AnyBuffer> largest_overlap, ffi::RemainingRets new_histories,
                                   int64_t linear_spring, int64_t absolute_normal, int64_t tangent_count) {
  return with_dual_type(parameters.element_type(), tangent_count, "jdem walls tangent pass", [&](auto zero) {
    return run_walls<decltype(zero)>(pool, parameters, walls, active, radius, position, velocity, angular_velocity,
                                     histories, force, torque, force_by_wall, moving_moment, resting_moment,
                                     largest_overlap, new_histories, linear_spring, absolute_normal);
  });
}

}  // namespace

// The bindings of the passes (operands, results, attributes; the tangent passes add tangent_count).
#define JDEM_PAIR_PASS_BINDING \
  ffi::Ffi::Bind() \
  .Ctx<ffi::ThreadPool>() \
  .Arg<ffi::AnyBuffer>()  /* parameters */ \
  .Arg<ffi::AnyBuffer>()  /* space */ \
  .Arg<ffi::AnyBuffer>()  /* pairs */ \
  .Arg<ffi::AnyBuffer>()  /* active */ \
  .Arg<ffi::AnyBuffer>()  /* radius */ \
  .Arg<ffi::AnyBuffer>()  /* position */ \
  .Arg<ffi::AnyBuffer>()  /* velocity */ \
  .Arg<ffi::AnyBuffer>()  /* angular_velocity */ \
  .Arg<ffi::AnyBuffer>()  /* max_overlap */ \
  .Arg<ffi::AnyBuffer>()  /* tangential_spring */ \
  .Arg<ffi::AnyBuffer>()  /* record */ \
  .Arg<ffi::AnyBuffer>()  /* recorded overlap (aliased) */ \
  .Arg<ffi::AnyBuffer>()  /* recorded normal_force (aliased) */ \
  .Arg<ffi::AnyBuffer>()  /* recorded tangential_force (aliased) */ \
  .Arg<ffi::AnyBuffer>()  /* recorded branch (aliased) */ \
  .Ret<ffi::AnyBuffer>()  /* force */ \
  .Ret<ffi::AnyBuffer>()  /* torque */ \
  .Ret<ffi::AnyBuffer>()  /* overlap */ \
  .Ret<ffi::AnyBuffer>()  /* normal_force */ \
  .Ret<ffi::AnyBuffer>()  /* tangential_force */ \
  .Ret<ffi::AnyBuffer>()  /* max_overlap */ \
  .Ret<ffi::AnyBuffer>()  /* tangential_spring */ \
  .Ret<ffi::AnyBuffer>()  /* branch */ \
  .Ret<ffi::AnyBuffer>()  /* largest_overlap */ \
  .Attr<int64_t>("space_kind") \
  .Attr<int64_t>("linear_spring") \
  .Attr<int64_t>("absolute_normal")

#define JDEM_WALLS_PASS_BINDING \
  ffi::Ffi::Bind() \
  .Ctx<ffi::ThreadPool>() \
  .Arg<ffi::AnyBuffer>()  /* parameters */ \
  .Arg<ffi::AnyBuffer>()  /* walls */ \
  .Arg<ffi::AnyBuffer>()  /* active */ \
  .Arg<ffi::AnyBuffer>()  /* radius */ \
  .Arg<ffi::AnyBuffer>()  /* position */ \
  .Arg<ffi::AnyBuffer>()  /* velocity */ \
  .Arg<ffi::AnyBuffer>()  /* angular_velocity */ \
  .RemainingArgs()  /* W max_overlap, W tangential_spring */ \
  .Ret<ffi::AnyBuffer>()  /* force */ \
  .Ret<ffi::AnyBuffer>()  /* torque */ \
  .Ret<ffi::AnyBuffer>()  /* force_by_wall */ \
  .Ret<ffi::AnyBuffer>()  /* moving_moment */ \
  .Ret<ffi::AnyBuffer>()  /* resting_moment */ \
  .Ret<ffi::AnyBuffer>()  /* largest_overlap */ \
  .RemainingRets()  /* W max_overlap, W tangential_spring */ \
  .Attr<int64_t>("linear_spring") \
  .Attr<int64_t>("absolute_normal")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemPairPass, dispatch, JDEM_PAIR_PASS_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemWallsPass, dispatch_walls, JDEM_WALLS_PASS_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemPairPassTangents, dispatch_tangents,
                              JDEM_PAIR_PASS_BINDING.Attr<int64_t>("tangent_count"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemWallsPassTangents, dispatch_walls_tangents,
                              JDEM_WALLS_PASS_BINDING.Attr<int64_t>("tangent_count"));
