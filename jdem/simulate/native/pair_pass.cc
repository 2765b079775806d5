// One fused pass over the pair slots: gathers, nearest image, kinematics, contact law, torques and the
// scatter of forces and torques onto the particles, for sphere-sphere contacts (JdemPairPass); and
// every particle against all of a cell's analytic walls (JdemWallsPass, at the end). Both are templates
// on their floating type: instantiated on the dual numbers of dual.h they are the tangent passes
// (JdemPairPassTangents, JdemWallsPassTangents: the results and their forward-mode derivatives).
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

// A pass's operands and results (a batch of members), each floating one a Column (dual.h): for a tangent pass
// with its tangents.
template <typename T>
struct Operands {
  Column<T> parameters;
  Column<T> space;
  const int32_t* pairs;
  const bool* active;
  Column<T> radius;
  Column<T> position;
  Column<T> velocity;
  Column<T> angular_velocity;
  Column<T> max_overlap;
  Column<T> spring;
  const bool* record;
  Column<T> force;
  Column<T> torque;
  Column<T> overlap;
  Column<T> normal_force;
  Column<T> tangential_force;
  Column<T> new_max_overlap;
  Column<T> new_spring;
  int8_t* branch;
  Column<T> largest_overlap;
  int64_t members;
  int64_t slots_per_member;
  int64_t particles_per_member;
  int64_t space_kind;
  bool linear_spring;
  bool absolute_normal;

  // Member m alone (one member): what m's participants read and write, indexed from m's first slot and particle.
  Operands member(int64_t m) const {
    const int64_t c = slots_per_member, n = particles_per_member;
    Operands view = *this;
    view.parameters = parameters.member(m, kParameterCount);
    view.space = space.member(m, kSpaceParameterCount);
    view.pairs = pairs + 2 * m * c;
    view.active = active + m * c;
    view.radius = radius.member(m, n);
    view.position = position.member(m, 3 * n);
    view.velocity = velocity.member(m, 3 * n);
    view.angular_velocity = angular_velocity.member(m, 3 * n);
    view.max_overlap = max_overlap.member(m, c);
    view.spring = spring.member(m, 3 * c);
    view.record = record + m;
    view.force = force.member(m, 3 * n);
    view.torque = torque.member(m, 3 * n);
    view.overlap = overlap.member(m, c);
    view.normal_force = normal_force.member(m, c);
    view.tangential_force = tangential_force.member(m, 3 * c);
    view.new_max_overlap = new_max_overlap.member(m, c);
    view.new_spring = new_spring.member(m, 3 * c);
    view.branch = branch + m * c;
    view.largest_overlap = largest_overlap.member(m, 1);
    view.members = 1;
    return view;
  }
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


// The tile's inputs for slots [begin, begin + count) of a member (`o`, one member's operands); the lanes
// beyond count are empty slots.
template <typename T>
void load_tile(const Operands<T>& o, const SpaceImage<T>& space, int64_t begin, int64_t count, Tile<T>& t) {
  const int64_t n = o.particles_per_member;
  const T cosine = space.cosine, sine = space.sine;
  for (int64_t l = 0; l < kTileSlots; ++l) {
    const bool used = l < count;
    const int64_t slot = used ? begin + l : begin;
    const int64_t first = o.pairs[2 * slot], second = o.pairs[2 * slot + 1];
    t.first[l] = used ? first : n;
    t.second[l] = used ? second : n;
    const int64_t i = std::min(first, n - 1), j = std::min(second, n - 1);
    T xi[3], xj[3], own_vj[3], own_wj[3];
    for (int k = 0; k < 3; ++k) {
      xi[k] = o.position.get(3 * i + k), xj[k] = o.position.get(3 * j + k);
      own_vj[k] = o.velocity.get(3 * j + k), own_wj[k] = o.angular_velocity.get(3 * j + k);
    }
    T image[3];
    const int turns = nearest_image(space, xi, xj, image);
    t.turns[l] = turns;
    T vj[3], wj[3];
    rotate(own_vj, turns, cosine, sine, vj);
    rotate(own_wj, turns, cosine, sine, wj);
    for (int k = 0; k < 3; ++k) {
      t.separation[k][l] = xi[k] - image[k];
      t.velocity_i[k][l] = o.velocity.get(3 * i + k);
      t.velocity_j[k][l] = vj[k];
      t.angular_velocity_i[k][l] = o.angular_velocity.get(3 * i + k);
      t.angular_velocity_j[k][l] = wj[k];
      t.spring[k][l] = used ? o.spring.get(3 * slot + k) : T(0);
    }
    t.radius_i[l] = o.radius.get(i);
    t.radius_j[l] = o.radius.get(j);
    t.active[l] = used && o.active[slot] ? 1 : 0;
    t.max_overlap[l] = used ? o.max_overlap.get(slot) : T(0);
  }
}

// The slots' results, and their forces and torques added onto i and j (j's rotated back into j's
// frame) in `force` and `torque`, (N, 3) accumulators of this member.
// The slot record (overlap, f_n, f_t, branch) only if `record`; returns the tile's largest overlap.
template <typename T>
T store_tile(const Tile<T>& t, const Operands<T>& o, const SpaceImage<T>& space, int64_t begin, int64_t count,
             bool record, const Column<T>& force, const Column<T>& torque) {
  const int64_t n = o.particles_per_member;
  const T cosine = space.cosine, sine = space.sine;
  T largest = T(-1);
  for (int64_t l = 0; l < count; ++l) {
    const int64_t slot = begin + l;
    T force_i[3], torque_i[3], torque_j[3];
    for (int k = 0; k < 3; ++k) {
      o.new_spring.set(3 * slot + k, t.new_spring[k][l]);
      force_i[k] = t.force_on_i[k][l];
      torque_i[k] = t.torque_on_i[k][l];
      torque_j[k] = t.torque_on_j[k][l];
    }
    o.new_max_overlap.set(slot, t.new_max_overlap[l]);
    const T overlap = t.overlap[l];
    largest = overlap > largest ? overlap : largest;
    if (record) {
      for (int k = 0; k < 3; ++k) o.tangential_force.set(3 * slot + k, t.tangential_force[k][l]);
      o.overlap.set(slot, overlap);
      o.normal_force.set(slot, t.normal_force[l]);
      o.branch[slot] = static_cast<int8_t>(t.branch[l]);
    }
    const int64_t i = t.first[l], j = t.second[l];
    if (i < n) {  // scatter-add with mode="drop": the sentinel N of an empty slot adds nothing
      for (int k = 0; k < 3; ++k) force.add(3 * i + k, force_i[k]), torque.add(3 * i + k, torque_i[k]);
    }
    if (j < n) {
      const T minus_force[3] = {-force_i[0], -force_i[1], -force_i[2]};
      T force_j[3], torque_j_frame[3];
      rotate(minus_force, -t.turns[l], cosine, sine, force_j);
      rotate(torque_j, -t.turns[l], cosine, sine, torque_j_frame);
      for (int k = 0; k < 3; ++k) force.add(3 * j + k, force_j[k]), torque.add(3 * j + k, torque_j_frame[k]);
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

// values [begin, end) of `column` set to x
template <typename T>
inline void fill(const Column<T>& column, int64_t begin, int64_t end, const T& x) {
  for (int64_t i = begin; i < end; ++i) column.set(i, x);
}

// The results of inactive slots, what compute_tile gives them (no contact: overlap -1, all else
// zero), written without gathering or evaluating them (the slot record only if `record`); they add
// nothing to the particles.
template <typename T>
void store_empty_tile(const Operands<T>& o, int64_t begin, int64_t count, bool record) {
  fill(o.new_max_overlap, begin, begin + count, T(0));
  fill(o.new_spring, 3 * begin, 3 * (begin + count), T(0));
  if (!record) return;
  fill(o.overlap, begin, begin + count, T(-1));
  fill(o.normal_force, begin, begin + count, T(0));
  fill(o.tangential_force, 3 * begin, 3 * (begin + count), T(0));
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
Partition partition_of(const Operands<T>& o) {  // o: one member's operands
  int64_t used = o.slots_per_member;
  while (used > 0 && !o.active[used - 1]) --used;
  const int64_t parts = used / kParticipantSlots;  // 1, 2 or 4: as many as a pool of 2 or 4 threads shares evenly
  return {used, parts >= kParticipants ? kParticipants : (parts >= 2 ? 2 : 1)};
}

// Part `part` of `parts` of [0, count) in whole tiles (the last one may be short): [first, last).
inline std::pair<int64_t, int64_t> part_of(int64_t count, int64_t part, int64_t parts) {
  const int64_t tiles = (count + kTileSlots - 1) / kTileSlots;
  return {std::min(count, tiles * part / parts * kTileSlots), std::min(count, tiles * (part + 1) / parts * kTileSlots)};
}

// Participant `participant` of one member (`o`, its operands): its part of the used slots, then its part of the
// empty ones. Returns the largest overlap of its slots (-1 if none is active).
template <typename T, bool kLinearSpring, bool kAbsoluteNormal>
T run_participant_as(const Operands<T>& o, Partition partition, int64_t participant, const Column<T>& force,
                     const Column<T>& torque) {
  T parameters[kParameterCount], space_values[kSpaceParameterCount];
  for (int q = 0; q < kParameterCount; ++q) parameters[q] = o.parameters.get(q);
  for (int q = 0; q < kSpaceParameterCount; ++q) space_values[q] = o.space.get(q);
  const SpaceImage<T> space(o.space_kind, space_values);
  const bool record = o.record[0];
  T largest = T(-1);
  Tile<T> tile;
  const auto [begin, end] = part_of(partition.used, participant, partition.participants);
  for (int64_t first = begin; first < end; first += kTileSlots) {
    const int64_t count = std::min(kTileSlots, end - first);
    if (none_active(o, first, count)) {
      store_empty_tile(o, first, count, record);
      continue;
    }
    load_tile(o, space, first, count, tile);
    compute_tile<T, kLinearSpring, kAbsoluteNormal>(parameters, tile);
    const T tile_largest = store_tile(tile, o, space, first, count, record, force, torque);
    largest = tile_largest > largest ? tile_largest : largest;
  }
  const auto [empty_begin, empty_end] = part_of(o.slots_per_member - partition.used, participant, partition.participants);
  store_empty_tile(o, partition.used + empty_begin, empty_end - empty_begin, record);
  return largest;
}

template <typename T>
T run_participant(const Operands<T>& o, Partition partition, int64_t participant, const Column<T>& force,
                  const Column<T>& torque) {
  T largest = T(-1);
  with_law_variant(o.linear_spring, o.absolute_normal, [&](auto linear_spring, auto absolute_normal) {
    largest = run_participant_as<T, decltype(linear_spring)::value, decltype(absolute_normal)::value>(
        o, partition, participant, force, torque);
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
  using Scalar = ScalarOf<T>;
  const int64_t n3 = 3 * o.particles_per_member;
  std::vector<Operands<T>> members;
  std::vector<Partition> partitions;
  int64_t most_participants = 1;
  for (int64_t member = 0; member < o.members; ++member) {
    members.push_back(o.member(member));
    partitions.push_back(partition_of(members.back()));
    most_participants = std::max(most_participants, partitions.back().participants);
  }
  const int64_t accumulator_values = n3 * kValuesPer<T>;  // an accumulator's scalars
  typename ScratchPool<Scalar>::Lease lease(
      accumulator_pool<Scalar>(), static_cast<size_t>(o.members * (most_participants - 1) * 2 * accumulator_values));
  Scalar* partial = lease.data();
  auto accumulators = [&members, partial, most_participants, n3, accumulator_values](int64_t member, int64_t participant) {
    if (participant == 0) return std::make_pair(members[member].force, members[member].torque);
    Scalar* base = partial + ((member * (most_participants - 1) + participant - 1) * 2) * accumulator_values;
    return std::make_pair(Column<T>::over(base, n3), Column<T>::over(base + accumulator_values, n3));
  };
  std::vector<T> largest(static_cast<size_t>(o.members * most_participants), T(-1));
  run_items(pool, o.members * most_participants,
            [n3, most_participants, &members, &partitions, &accumulators, &largest](int64_t item) {
              const int64_t member = item / most_participants, participant = item % most_participants;
              if (participant >= partitions[member].participants) return;
              auto [force, torque] = accumulators(member, participant);
              if (participant == 0) {
                fill(force, 0, n3, T(0));
                fill(torque, 0, n3, T(0));
              }
              largest[item] = run_participant(members[member], partitions[member], participant, force, torque);
            });
  for (int64_t member = 0; member < o.members; ++member) {
    const auto member_largest = largest.begin() + member * most_participants;
    members[member].largest_overlap.set(0, *std::max_element(member_largest, member_largest + most_participants));
  }
  if (most_participants == 1) return;
  const int64_t chunks = (n3 + kSumChunk - 1) / kSumChunk;
  run_items(pool, o.members * chunks, [n3, chunks, &members, &partitions, &accumulators](int64_t item) {
    const int64_t member = item / chunks, begin = (item % chunks) * kSumChunk, end = std::min(n3, begin + kSumChunk);
    const Column<T>& total_force = members[member].force;
    const Column<T>& total_torque = members[member].torque;
    for (int64_t participant = 1; participant < partitions[member].participants; ++participant) {
      auto [force, torque] = accumulators(member, participant);
      for (int64_t k = begin; k < end; ++k) {
        total_force.add(k, force.get(k)), total_torque.add(k, torque.get(k));
        force.set(k, T(0)), torque.set(k, T(0));
      }
    }
  });
}

// ---------------------------------------------------------------------------------------------
// Tangent passes (JdemPairPassTangents, JdemWallsPassTangents): the same passes on dual numbers (dual.h),
// float64, with K tangents (attribute tangent_count, 1 or 2): besides the pass's operands and results, each
// floating operand's tangents (K, ...) after them (per member: (B, K, ...) for (B, ...)) and each floating
// result's likewise; the results' directional derivatives along the operands' K tangents, in one pass
// (jdem.simulate.pair_pass's forward mode). A pair tangent pass's operands are the pair pass's, then the
// tangents of parameters, space, radius, position, velocity, angular_velocity, max_overlap, tangential_spring
// and of the recorded overlap, normal_force and tangential_force (aliased to their results' tangents, not read);
// its results the pair pass's, then the tangents of force, torque, overlap, normal_force, tangential_force,
// max_overlap, tangential_spring and largest_overlap. A walls tangent pass's remaining operands are the W
// max_overlap and W tangential_spring histories, then the tangents of parameters, walls, radius, position,
// velocity and angular_velocity, then those of the 2 W histories; its remaining results likewise (the new
// histories, the tangents of force, torque, force_by_wall, moving_moment, resting_moment and largest_overlap,
// the new histories' tangents).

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

// A floating operand or result of a pass and, in a tangent pass, its tangents (K times as many values, the
// tangent axis before the member's own: (B, K, ...) for values (B, ...)); `tangents` is null in a primal pass.
struct Floating {
  const ffi::AnyBuffer* values;
  const ffi::AnyBuffer* tangents;
};

// True if every floating buffer holds values of T's floating type and its tangents K times as many of them.
template <typename T>
bool floating_consistent(std::initializer_list<Floating> buffers) {
  constexpr ffi::DataType type = std::is_same_v<ScalarOf<T>, double> ? ffi::DataType::F64 : ffi::DataType::F32;
  constexpr size_t tangents = kValuesPer<T> - 1;
  for (const Floating& buffer : buffers) {
    if (buffer.values->element_type() != type) return false;
    if (tangents == 0) continue;
    if (buffer.tangents == nullptr || buffer.tangents->element_type() != type ||
        buffer.tangents->element_count() != tangents * buffer.values->element_count()) {
      return false;
    }
  }
  return true;
}

template <typename T>
Column<T> column_of(const Floating& buffer) {
  if constexpr (kValuesPer<T> == 1) {
    return {static_cast<T*>(buffer.values->untyped_data())};
  } else {
    using V = ScalarOf<T>;
    return {static_cast<V*>(buffer.values->untyped_data()), static_cast<V*>(buffer.tangents->untyped_data()), 0};
  }
}

// The pair pass's floating operands and results (with their tangents in a tangent pass).
struct PairFloating {
  Floating parameters, space, radius, position, velocity, angular_velocity, max_overlap, spring;
  Floating force, torque, overlap, normal_force, tangential_force, new_max_overlap, new_spring, largest_overlap;
};

template <typename T>
ffi::Error run(ffi::ThreadPool& pool, const PairFloating& f, ffi::AnyBuffer pairs, ffi::AnyBuffer active,
               ffi::AnyBuffer record, ffi::Result<ffi::AnyBuffer> branch, int64_t space_kind, int64_t linear_spring,
               int64_t absolute_normal) {
  const int64_t members = f.parameters.values->element_count() / kParameterCount;
  const int64_t slots = active.element_count(), particles = f.radius.values->element_count();
  const auto count = [](const Floating& buffer) { return static_cast<int64_t>(buffer.values->element_count()); };
  const bool consistent =
      floating_consistent<T>({f.parameters, f.space, f.radius, f.position, f.velocity, f.angular_velocity, f.max_overlap,
                              f.spring, f.force, f.torque, f.overlap, f.normal_force, f.tangential_force,
                              f.new_max_overlap, f.new_spring, f.largest_overlap}) &&
      count(f.parameters) == members * kParameterCount && members > 0 &&
      count(f.space) == members * kSpaceParameterCount && slots % members == 0 && particles % members == 0 &&
      particles > 0 && pairs.element_count() == static_cast<size_t>(2 * slots) &&
      count(f.position) == 3 * particles && count(f.velocity) == 3 * particles &&
      count(f.angular_velocity) == 3 * particles && count(f.max_overlap) == slots && count(f.spring) == 3 * slots &&
      count(f.force) == 3 * particles && count(f.torque) == 3 * particles && count(f.overlap) == slots &&
      count(f.normal_force) == slots && count(f.tangential_force) == 3 * slots && count(f.new_max_overlap) == slots &&
      count(f.new_spring) == 3 * slots && count(f.largest_overlap) == members &&
      pairs.element_type() == ffi::DataType::S32 && active.element_type() == ffi::DataType::PRED &&
      branch->element_type() == ffi::DataType::S8 && record.element_count() == static_cast<size_t>(members) &&
      record.element_type() == ffi::DataType::PRED && space_kind >= 0 && space_kind <= 2;
  if (!consistent) return ffi::Error::InvalidArgument("jdem pair pass: inconsistent operand shapes or types");
  const Operands<T> o{column_of<T>(f.parameters),
                      column_of<T>(f.space),
                      pairs.typed_data<int32_t>(),
                      active.typed_data<bool>(),
                      column_of<T>(f.radius),
                      column_of<T>(f.position),
                      column_of<T>(f.velocity),
                      column_of<T>(f.angular_velocity),
                      column_of<T>(f.max_overlap),
                      column_of<T>(f.spring),
                      record.typed_data<bool>(),
                      column_of<T>(f.force),
                      column_of<T>(f.torque),
                      column_of<T>(f.overlap),
                      column_of<T>(f.normal_force),
                      column_of<T>(f.tangential_force),
                      column_of<T>(f.new_max_overlap),
                      column_of<T>(f.new_spring),
                      branch->typed_data<int8_t>(),
                      column_of<T>(f.largest_overlap),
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
  const PairFloating f{{&parameters, nullptr},   {&space, nullptr},        {&radius, nullptr},
                       {&position, nullptr},     {&velocity, nullptr},     {&angular_velocity, nullptr},
                       {&max_overlap, nullptr},  {&spring, nullptr},       {&*force, nullptr},
                       {&*torque, nullptr},      {&*overlap, nullptr},     {&*normal_force, nullptr},
                       {&*tangential_force, nullptr}, {&*new_max_overlap, nullptr}, {&*new_spring, nullptr},
                       {&*largest_overlap, nullptr}};
  return with_float_type(parameters.element_type(), "jdem pair pass", [&](auto zero) {
    return run<decltype(zero)>(pool, f, pairs, active, record, branch, space_kind, linear_spring, absolute_normal);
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
  Column<T> parameters;
  Column<T> walls;
  const bool* active;
  Column<T> radius;
  Column<T> position;
  Column<T> velocity;
  Column<T> angular_velocity;
  std::vector<Column<T>> max_overlap, spring;  // per wall
  Column<T> force;
  Column<T> torque;
  Column<T> force_by_wall;
  Column<T> moving_moment;
  Column<T> resting_moment;
  Column<T> largest_overlap;
  std::vector<Column<T>> new_max_overlap, new_spring;  // per wall
  int64_t members, walls_per_member, particles_per_member;
  bool linear_spring, absolute_normal;

  // Member m alone (one member), indexed from its first particle.
  WallsOperands member(int64_t m) const {
    const int64_t n = particles_per_member, w = walls_per_member;
    WallsOperands view = *this;
    view.parameters = parameters.member(m, kParameterCount);
    view.walls = walls.member(m, w * kWallParameterCount);
    view.active = active + m * n;
    view.radius = radius.member(m, n);
    view.position = position.member(m, 3 * n);
    view.velocity = velocity.member(m, 3 * n);
    view.angular_velocity = angular_velocity.member(m, 3 * n);
    view.force = force.member(m, 3 * n);
    view.torque = torque.member(m, 3 * n);
    view.force_by_wall = force_by_wall.member(m, 3 * w);
    view.moving_moment = moving_moment.member(m, 1);
    view.resting_moment = resting_moment.member(m, 1);
    view.largest_overlap = largest_overlap.member(m, 1);
    for (int64_t k = 0; k < w; ++k) {
      view.max_overlap[k] = max_overlap[k].member(m, n), view.spring[k] = spring[k].member(m, 3 * n);
      view.new_max_overlap[k] = new_max_overlap[k].member(m, n), view.new_spring[k] = new_spring[k].member(m, 3 * n);
    }
    view.members = 1;
    return view;
  }
};

// One block's sums over its particles: each wall's force (3 W), the moving and resting moments, the
// largest overlap.
template <typename T>
struct WallSums {
  std::vector<T> force_by_wall;
  T moving_moment = T(0), resting_moment = T(0), largest_overlap = T(0);
};

// Particles [begin, end) of a member (`o`, its operands): their results, and the block's sums in `sums`.
template <typename T, bool kLinearSpring, bool kAbsoluteNormal>
void run_walls_block_as(const WallsOperands<T>& o, int64_t begin, int64_t end, WallSums<T>& sums) {
  const int64_t walls = o.walls_per_member;
  T p[kParameterCount];
  for (int q = 0; q < kParameterCount; ++q) p[q] = o.parameters.get(q);
  std::vector<WallGeometry<T>> geometry;
  std::vector<char> in_place;  // per wall: are the new histories the old ones' buffers (aliased)?
  for (int64_t w = 0; w < walls; ++w) {
    T row[kWallParameterCount];
    for (int q = 0; q < kWallParameterCount; ++q) row[q] = o.walls.get(w * kWallParameterCount + q);
    geometry.emplace_back(row);
    in_place.push_back(o.new_spring[w].same_buffers(o.spring[w]) && o.new_max_overlap[w].same_buffers(o.max_overlap[w]));
  }
  sums.force_by_wall.assign(3 * walls, T(0));
  for (int64_t i = begin; i < end; ++i) {
    const T a = o.radius.get(i);
    const T x[3] = {o.position.get(3 * i), o.position.get(3 * i + 1), o.position.get(3 * i + 2)};
    const bool active = o.active[i];
    const T axis_distance_squared = x[0] * x[0] + x[1] * x[1];
    T force[3] = {T(0), T(0), T(0)}, torque[3] = {T(0), T(0), T(0)};
    for (int64_t w = 0; w < walls; ++w) {
      T distance = T(0), n[3], surface_velocity[3];
      // A fixed particle has no wall contact (ContactKinematics.only_where).
      const bool candidate = active && may_touch(geometry[w], x, a, axis_distance_squared);
      if (candidate) wall_contact(geometry[w], x, distance, n, surface_velocity);
      const T overlap = a - distance;
      const Column<T>& new_max_overlap = o.new_max_overlap[w];
      const Column<T>& new_spring = o.new_spring[w];
      if (!candidate || !(overlap > T(0))) {  // what the law gives: no force or torque, a reset history
        if (!in_place[w] || !all_zero(new_max_overlap.get(i)) || !all_zero(new_spring.get(3 * i)) ||
            !all_zero(new_spring.get(3 * i + 1)) || !all_zero(new_spring.get(3 * i + 2))) {
          new_max_overlap.set(i, T(0));
          for (int k = 0; k < 3; ++k) new_spring.set(3 * i + k, T(0));
        }
        continue;
      }
      sums.largest_overlap = overlap > sums.largest_overlap ? overlap : sums.largest_overlap;
      // Kinematics (sphere_wall_kinematics): the relative velocity at the contact point (lever a − δ/2)
      // split into normal and tangential parts.
      const T lever = a - T(0.5) * overlap;
      const T v[3] = {o.velocity.get(3 * i), o.velocity.get(3 * i + 1), o.velocity.get(3 * i + 2)};
      const T omega[3] = {o.angular_velocity.get(3 * i), o.angular_velocity.get(3 * i + 1),
                          o.angular_velocity.get(3 * i + 2)};
      T spin[3];
      cross(omega, n, spin);
      T relative[3];
      #pragma GCC unroll 3
      for (int k = 0; k < 3; ++k) relative[k] = v[k] - lever * spin[k] - surface_velocity[k];
      const T normal_velocity = dot(relative, n);
      T tangential_velocity[3];
      #pragma GCC unroll 3
      for (int k = 0; k < 3; ++k) tangential_velocity[k] = relative[k] - normal_velocity * n[k];
      const T old_spring[3] = {o.spring[w].get(3 * i), o.spring[w].get(3 * i + 1), o.spring[w].get(3 * i + 2)};
      LawResult<T> r;
      contact_law<T, kLinearSpring, kAbsoluteNormal>(p, overlap, n, T(2) * a, normal_velocity, tangential_velocity,
                                                     o.max_overlap[w].get(i), old_spring, r);
      T moment[3];
      cross(n, r.force_on_i, moment);
      T wall_torque[3];  // contact_torque: −(a − δ/2) n × F
      #pragma GCC unroll 3
      for (int k = 0; k < 3; ++k) {
        wall_torque[k] = -lever * moment[k];
        force[k] += r.force_on_i[k];
        torque[k] += wall_torque[k];
        sums.force_by_wall[3 * w + k] += r.force_on_i[k];
        new_spring.set(3 * i + k, r.spring[k]);
      }
      new_max_overlap.set(i, r.max_overlap);
      // The axial moment about z (jdem.contact.geometry.axial_moment_Nm), to the moving or the resting surface.
      const T axial = x[0] * r.force_on_i[1] - x[1] * r.force_on_i[0] + wall_torque[2];
      const bool moving = surface_velocity[0] != T(0) || surface_velocity[1] != T(0) || surface_velocity[2] != T(0);
      (moving ? sums.moving_moment : sums.resting_moment) += axial;
    }
    for (int k = 0; k < 3; ++k) o.force.set(3 * i + k, force[k]), o.torque.set(3 * i + k, torque[k]);
  }
}

// The walls pass's buffers: the floating operands and results (with their tangents in a tangent pass), the walls'
// old and new histories (W max_overlap, then W tangential_spring) likewise.
struct WallsBuffers {
  Floating parameters, walls, radius, position, velocity, angular_velocity;
  Floating force, torque, force_by_wall, moving_moment, resting_moment, largest_overlap;
  std::vector<Floating> histories, new_histories;
};

template <typename T>
ffi::Error run_walls(ffi::ThreadPool& pool, const WallsBuffers& b, ffi::AnyBuffer active, int64_t linear_spring,
                     int64_t absolute_normal) {
  const auto count = [](const Floating& buffer) { return static_cast<int64_t>(buffer.values->element_count()); };
  const int64_t members = count(b.parameters) / kParameterCount;
  const int64_t particles = count(b.radius);
  const int64_t wall_values = count(b.walls);
  const int64_t walls_per_member = members > 0 ? wall_values / (members * kWallParameterCount) : 0;
  bool consistent =
      floating_consistent<T>({b.parameters, b.walls, b.radius, b.position, b.velocity, b.angular_velocity, b.force,
                              b.torque, b.force_by_wall, b.moving_moment, b.resting_moment, b.largest_overlap}) &&
      count(b.parameters) == members * kParameterCount && members > 0 && particles % members == 0 && particles > 0 &&
      walls_per_member > 0 && wall_values == members * walls_per_member * kWallParameterCount &&
      active.element_count() == static_cast<size_t>(particles) && active.element_type() == ffi::DataType::PRED &&
      count(b.position) == 3 * particles && count(b.velocity) == 3 * particles &&
      count(b.angular_velocity) == 3 * particles && count(b.force) == 3 * particles &&
      count(b.torque) == 3 * particles && b.histories.size() == static_cast<size_t>(2 * walls_per_member) &&
      b.new_histories.size() == static_cast<size_t>(2 * walls_per_member) &&
      count(b.force_by_wall) == 3 * members * walls_per_member && count(b.moving_moment) == members &&
      count(b.resting_moment) == members && count(b.largest_overlap) == members;
  for (size_t h = 0; consistent && h < b.histories.size(); ++h) {
    const int64_t width = static_cast<int64_t>(h) < walls_per_member ? 1 : 3;
    consistent = floating_consistent<T>({b.histories[h], b.new_histories[h]}) &&
                 count(b.histories[h]) == width * particles && count(b.new_histories[h]) == width * particles;
  }
  if (!consistent) return ffi::Error::InvalidArgument("jdem walls pass: inconsistent operand shapes or types");
  WallsOperands<T> o{column_of<T>(b.parameters), column_of<T>(b.walls), active.typed_data<bool>(),
                     column_of<T>(b.radius), column_of<T>(b.position), column_of<T>(b.velocity),
                     column_of<T>(b.angular_velocity), {}, {}, column_of<T>(b.force), column_of<T>(b.torque),
                     column_of<T>(b.force_by_wall), column_of<T>(b.moving_moment), column_of<T>(b.resting_moment),
                     column_of<T>(b.largest_overlap), {}, {}, members, walls_per_member, particles / members,
                     linear_spring != 0, absolute_normal != 0};
  for (int64_t h = 0; h < 2 * walls_per_member; ++h) {
    (h < walls_per_member ? o.max_overlap : o.spring).push_back(column_of<T>(b.histories[h]));
    (h < walls_per_member ? o.new_max_overlap : o.new_spring).push_back(column_of<T>(b.new_histories[h]));
  }
  const int64_t per_member = o.particles_per_member;
  const int64_t blocks = (per_member + kWallBlockParticles - 1) / kWallBlockParticles;
  std::vector<WallsOperands<T>> views;
  for (int64_t member = 0; member < members; ++member) views.push_back(o.member(member));
  std::vector<WallSums<T>> sums(members * blocks);
  run_items(pool, members * blocks, [&views, &sums, per_member, blocks](int64_t item) {
    const int64_t member = item / blocks, block = item % blocks;
    const int64_t begin = block * kWallBlockParticles, end = std::min(per_member, begin + kWallBlockParticles);
    const WallsOperands<T>& view = views[member];
    with_law_variant(view.linear_spring, view.absolute_normal, [&](auto linear_spring, auto absolute_normal) {
      run_walls_block_as<T, decltype(linear_spring)::value, decltype(absolute_normal)::value>(view, begin, end,
                                                                                                 sums[item]);
    });
  });
  const int64_t walls_values = 3 * walls_per_member;
  for (int64_t member = 0; member < members; ++member) {
    const WallsOperands<T>& view = views[member];
    std::vector<T> member_force(static_cast<size_t>(walls_values), T(0));
    T moving = T(0), resting = T(0), largest = T(0);
    for (int64_t block = 0; block < blocks; ++block) {
      const WallSums<T>& s = sums[member * blocks + block];
      for (int64_t k = 0; k < walls_values; ++k) member_force[k] += s.force_by_wall[k];
      moving += s.moving_moment, resting += s.resting_moment;
      largest = s.largest_overlap > largest ? s.largest_overlap : largest;
    }
    for (int64_t k = 0; k < walls_values; ++k) view.force_by_wall.set(k, member_force[k]);
    view.moving_moment.set(0, moving), view.resting_moment.set(0, resting), view.largest_overlap.set(0, largest);
  }
  return ffi::Error::Success();
}

inline ffi::AnyBuffer as_buffer(const ffi::AnyBuffer& buffer) { return buffer; }
inline ffi::AnyBuffer as_buffer(ffi::Result<ffi::AnyBuffer> result) { return *result; }

// `count` buffers of `buffers` (remaining operands or results) from `first` into `keep`, then as many tangents
// from `first + tangent_offset` (none if tangent_offset < 0: a primal pass); false if one is missing.
template <typename Buffers>
bool collect(Buffers& buffers, int64_t first, int64_t count, int64_t tangent_offset, std::vector<ffi::AnyBuffer>& keep) {
  const int64_t parts = tangent_offset < 0 ? 1 : 2;
  for (int64_t part = 0; part < parts; ++part) {
    for (int64_t h = 0; h < count; ++h) {
      auto buffer = buffers.template get<ffi::AnyBuffer>(first + h + part * tangent_offset);
      if (!buffer.has_value()) return false;
      keep.push_back(as_buffer(*buffer));
    }
  }
  return true;
}

// The Floating histories of `keep` (as `collect` filled it with `count` buffers and, if `tangents`, theirs).
inline std::vector<Floating> histories_of(const std::vector<ffi::AnyBuffer>& keep, int64_t count, bool tangents) {
  std::vector<Floating> histories;
  for (int64_t h = 0; h < count; ++h) histories.push_back({&keep[h], tangents ? &keep[count + h] : nullptr});
  return histories;
}

// The walls pass (tangent_count 0) or its tangent pass: the histories (and the tangents) are the remaining
// operands and results (module comment).
ffi::Error walls_pass(ffi::ThreadPool pool, const ffi::AnyBuffer* primal[7], ffi::RemainingArgs arguments,
                      ffi::Result<ffi::AnyBuffer>* results[6], ffi::RemainingRets returned, int64_t linear_spring,
                      int64_t absolute_normal, int64_t tangent_count) {
  const bool tangents = tangent_count > 0;
  // remaining operands: 2W histories (+ 6 tangents of the fixed operands + 2W history tangents)
  const int64_t remaining = static_cast<int64_t>(arguments.size());
  const int64_t history_count = tangents ? (remaining - 6) / 2 : remaining;  // 2W
  std::vector<ffi::AnyBuffer> old_histories, new_histories, fixed_tangents, result_tangents;
  old_histories.reserve(2 * history_count), new_histories.reserve(2 * history_count);
  bool found = collect(arguments, 0, history_count, tangents ? 6 + history_count : -1, old_histories) &&
               collect(returned, 0, history_count, tangents ? 6 + history_count : -1, new_histories) &&
               static_cast<int64_t>(returned.size()) == remaining;
  if (tangents && found) {
    fixed_tangents.reserve(6), result_tangents.reserve(6);
    found = collect(arguments, history_count, 6, -1, fixed_tangents) &&
            collect(returned, history_count, 6, -1, result_tangents);
  }
  if (!found || (tangents && history_count % 2 != 0)) {
    return ffi::Error::InvalidArgument("jdem walls pass: inconsistent operands");
  }
  auto with = [&](int index, bool result) -> Floating {
    const ffi::AnyBuffer* values = result ? &**results[index] : primal[index + 1];
    const ffi::AnyBuffer* tangent = tangents ? &(result ? result_tangents : fixed_tangents)[index] : nullptr;
    return {values, tangent};
  };
  const WallsBuffers b{with(0, false), with(1, false), with(2, false), with(3, false), with(4, false), with(5, false),
                       with(0, true),  with(1, true),  with(2, true),  with(3, true),  with(4, true),  with(5, true),
                       histories_of(old_histories, history_count, tangents),
                       histories_of(new_histories, history_count, tangents)};
  const ffi::AnyBuffer& active = *primal[0];
  auto body = [&](auto zero) { return run_walls<decltype(zero)>(pool, b, active, linear_spring, absolute_normal); };
  return tangents ? with_dual_type(primal[1]->element_type(), tangent_count, "jdem walls tangent pass", body)
                  : with_float_type(primal[1]->element_type(), "jdem walls pass", body);
}

ffi::Error dispatch_walls(ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer walls, ffi::AnyBuffer active,
                          ffi::AnyBuffer radius, ffi::AnyBuffer position, ffi::AnyBuffer velocity,
                          ffi::AnyBuffer angular_velocity, ffi::RemainingArgs histories,
                          ffi::Result<ffi::AnyBuffer> force, ffi::Result<ffi::AnyBuffer> torque,
                          ffi::Result<ffi::AnyBuffer> force_by_wall, ffi::Result<ffi::AnyBuffer> moving_moment,
                          ffi::Result<ffi::AnyBuffer> resting_moment, ffi::Result<ffi::AnyBuffer> largest_overlap,
                          ffi::RemainingRets new_histories, int64_t linear_spring, int64_t absolute_normal) {
  const ffi::AnyBuffer* primal[7] = {&active, &parameters, &walls, &radius, &position, &velocity, &angular_velocity};
  ffi::Result<ffi::AnyBuffer>* results[6] = {&force, &torque, &force_by_wall, &moving_moment, &resting_moment,
                                             &largest_overlap};
  return walls_pass(pool, primal, histories, results, new_histories, linear_spring, absolute_normal, 0);
}

ffi::Error dispatch_tangents(
    ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer space, ffi::AnyBuffer pairs, ffi::AnyBuffer active,
    ffi::AnyBuffer radius, ffi::AnyBuffer position, ffi::AnyBuffer velocity, ffi::AnyBuffer angular_velocity,
    ffi::AnyBuffer max_overlap, ffi::AnyBuffer spring, ffi::AnyBuffer record, ffi::AnyBuffer, ffi::AnyBuffer,
    ffi::AnyBuffer, ffi::AnyBuffer, ffi::AnyBuffer d_parameters, ffi::AnyBuffer d_space, ffi::AnyBuffer d_radius,
    ffi::AnyBuffer d_position, ffi::AnyBuffer d_velocity, ffi::AnyBuffer d_angular_velocity, ffi::AnyBuffer d_max_overlap,
    ffi::AnyBuffer d_spring, ffi::AnyBuffer, ffi::AnyBuffer, ffi::AnyBuffer, ffi::Result<ffi::AnyBuffer> force,
    ffi::Result<ffi::AnyBuffer> torque, ffi::Result<ffi::AnyBuffer> overlap, ffi::Result<ffi::AnyBuffer> normal_force,
    ffi::Result<ffi::AnyBuffer> tangential_force, ffi::Result<ffi::AnyBuffer> new_max_overlap,
    ffi::Result<ffi::AnyBuffer> new_spring, ffi::Result<ffi::AnyBuffer> branch, ffi::Result<ffi::AnyBuffer> largest_overlap,
    ffi::Result<ffi::AnyBuffer> d_force, ffi::Result<ffi::AnyBuffer> d_torque, ffi::Result<ffi::AnyBuffer> d_overlap,
    ffi::Result<ffi::AnyBuffer> d_normal_force, ffi::Result<ffi::AnyBuffer> d_tangential_force,
    ffi::Result<ffi::AnyBuffer> d_new_max_overlap, ffi::Result<ffi::AnyBuffer> d_new_spring,
    ffi::Result<ffi::AnyBuffer> d_largest_overlap, int64_t space_kind, int64_t linear_spring, int64_t absolute_normal,
    int64_t tangent_count) {
  // The unnamed operands are the slot record and its tangents, aliased to the results of the same names: not read.
  const PairFloating f{{&parameters, &d_parameters},
                       {&space, &d_space},
                       {&radius, &d_radius},
                       {&position, &d_position},
                       {&velocity, &d_velocity},
                       {&angular_velocity, &d_angular_velocity},
                       {&max_overlap, &d_max_overlap},
                       {&spring, &d_spring},
                       {&*force, &*d_force},
                       {&*torque, &*d_torque},
                       {&*overlap, &*d_overlap},
                       {&*normal_force, &*d_normal_force},
                       {&*tangential_force, &*d_tangential_force},
                       {&*new_max_overlap, &*d_new_max_overlap},
                       {&*new_spring, &*d_new_spring},
                       {&*largest_overlap, &*d_largest_overlap}};
  return with_dual_type(parameters.element_type(), tangent_count, "jdem pair tangent pass", [&](auto zero) {
    return run<decltype(zero)>(pool, f, pairs, active, record, branch, space_kind, linear_spring, absolute_normal);
  });
}

ffi::Error dispatch_walls_tangents(ffi::ThreadPool pool, ffi::AnyBuffer parameters, ffi::AnyBuffer walls,
                                   ffi::AnyBuffer active, ffi::AnyBuffer radius, ffi::AnyBuffer position,
                                   ffi::AnyBuffer velocity, ffi::AnyBuffer angular_velocity, ffi::RemainingArgs remaining,
                                   ffi::Result<ffi::AnyBuffer> force, ffi::Result<ffi::AnyBuffer> torque,
                                   ffi::Result<ffi::AnyBuffer> force_by_wall, ffi::Result<ffi::AnyBuffer> moving_moment,
                                   ffi::Result<ffi::AnyBuffer> resting_moment,
                                   ffi::Result<ffi::AnyBuffer> largest_overlap, ffi::RemainingRets returned,
                                   int64_t linear_spring, int64_t absolute_normal, int64_t tangent_count) {
  const ffi::AnyBuffer* primal[7] = {&active, &parameters, &walls, &radius, &position, &velocity, &angular_velocity};
  ffi::Result<ffi::AnyBuffer>* results[6] = {&force, &torque, &force_by_wall, &moving_moment, &resting_moment,
                                             &largest_overlap};
  if (tangent_count <= 0) return ffi::Error::InvalidArgument("jdem walls tangent pass: tangent_count must be 1 or 2");
  return walls_pass(pool, primal, remaining, results, returned, linear_spring, absolute_normal, tangent_count);
}

}  // namespace

// The bindings of the passes: operands, results, attributes (the walls tangent pass adds tangent_count to the walls
// pass's; the pair tangent pass's is spelled out below).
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
// The pair tangent pass: the pair pass's operands and results, then their tangents ("Tangent passes" above).
XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemPairPassTangents, dispatch_tangents,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()  /* parameters, space, pairs */
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()  /* active, radius, position */
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()  /* velocity, angular_velocity, max_overlap */
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()  /* tangential_spring, record */
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()  /* recorded */
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()  /* tangents */
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>().Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()  /* force, torque, overlap */
                                  .Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()  /* normal, tangential, max_overlap */
                                  .Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()  /* spring, branch, largest */
                                  .Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()  /* tangents */
                                  .Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>().Ret<ffi::AnyBuffer>()
                                  .Attr<int64_t>("space_kind")
                                  .Attr<int64_t>("linear_spring")
                                  .Attr<int64_t>("absolute_normal")
                                  .Attr<int64_t>("tangent_count"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemWallsPassTangents, dispatch_walls_tangents,
                              JDEM_WALLS_PASS_BINDING.Attr<int64_t>("tangent_count"));
