// The contact list's candidate search (JdemContactSearch): every pair (i, j), i < j, not both fixed,
// whose surfaces are closer than the skin through the space's nearest image, found through a cell
// list and written sorted by the key i·N + j. The XLA FFI CPU kernel behind
// jdem.simulate.contact_list.find_candidates (see that module), which gives the same pairs, keys and
// needs as the JAX search there; it needs no per-cell capacity and no (N, K, M) candidate arrays.
//
// Operands (B = product of the leading batch axes, N particles per member, M cells, K = the width of
// the neighbour table):
//   space (B, 8): box size x, y, z, periodic x, y, z (1 or 0), cos and sin of the sector angle
//   position (B, N, 3), radius (B, N), fixed (B, N) bool, cell (B, N) int32 in [0, M),
//   neighbours (B, M, K) int32: for each cell, every cell (itself included, each once) whose
//     particles it must test, the relation symmetric, rows padded with M
// Results: pairs (B, C, 2) int32 (sentinel N in empty slots), keys (B, C) int64 (N² in empty slots),
//   needed_pairs (B,) int32 (all candidates, which may exceed C: then the first C in key order are
//   written), needed_per_cell (B,) int32 (the largest cell occupancy).
// Attributes: space_kind (0 free, 1 periodic box, 2 periodic sector), skin_m.
//
// Each particle i tests the particles j > i of the cells in its cell's row and keeps those with
// |x_i − image(x_j)| < a_i + a_j + skin, in ascending j. Particles are cut into blocks that run on
// XLA's threads, each into its own buffer, and the blocks are written in order: the list does not
// depend on the number of threads.

#include <algorithm>
#include <cstdint>
#include <vector>

#include "common.h"

namespace ffi = xla::ffi;

namespace {

using namespace jdem_native;

constexpr int64_t kBlockParticles = 512;

template <typename T>
struct SearchOperands {
  const T* space;
  const T* position;
  const T* radius;
  const bool* fixed;
  const int32_t* cell;
  const int32_t* neighbours;
  int32_t* pairs;
  int64_t* keys;
  int32_t* needed_pairs;
  int32_t* needed_per_cell;
  int64_t members, particles, cells, row_width, capacity, space_kind;
  T skin;
};

// The particles of each cell, in ascending index: cell c holds order[start[c] .. start[c + 1]).
struct CellList {
  std::vector<int32_t> start, order;
  int32_t largest = 0;
};

CellList cell_list(const int32_t* cell, int64_t particles, int64_t cells) {
  CellList list;
  list.start.assign(cells + 1, 0);
  for (int64_t i = 0; i < particles; ++i) ++list.start[cell[i] + 1];
  for (int64_t c = 0; c < cells; ++c) {
    list.largest = std::max(list.largest, list.start[c + 1]);
    list.start[c + 1] += list.start[c];
  }
  list.order.resize(particles);
  std::vector<int32_t> next(list.start.begin(), list.start.end() - 1);
  for (int64_t i = 0; i < particles; ++i) list.order[next[cell[i]]++] = static_cast<int32_t>(i);
  return list;
}

// The candidates of particles [begin, end) of one member: their partners j, ascending per particle,
// and how many each has.
template <typename T>
void search_block(const SearchOperands<T>& o, int64_t member, const CellList& list, int64_t begin, int64_t end,
                  std::vector<int32_t>& partners, std::vector<int32_t>& counts) {
  const int64_t n = o.particles;
  const SpaceImage<T> space(o.space_kind, o.space + member * kSpaceParameterCount);
  const T* position = o.position + member * 3 * n;
  const T* radius = o.radius + member * n;
  const bool* fixed = o.fixed + member * n;
  const int32_t* cell = o.cell + member * n;
  const int32_t* neighbours = o.neighbours + member * o.cells * o.row_width;
  for (int64_t i = begin; i < end; ++i) {
    const size_t first = partners.size();
    const T* xi = position + 3 * i;
    const int32_t* row = neighbours + static_cast<int64_t>(cell[i]) * o.row_width;
    for (int64_t k = 0; k < o.row_width; ++k) {
      const int32_t other_cell = row[k];
      if (other_cell < 0 || other_cell >= o.cells) continue;  // padding
      for (int32_t slot = list.start[other_cell]; slot < list.start[other_cell + 1]; ++slot) {
        const int32_t j = list.order[slot];
        if (j <= i || (fixed[i] && fixed[j])) continue;
        T image[3];
        nearest_image(space, xi, position + 3 * j, image);
        const T separation[3] = {xi[0] - image[0], xi[1] - image[1], xi[2] - image[2]};
        const T distance = std::sqrt(separation[0] * separation[0] + separation[1] * separation[1] +
                                     separation[2] * separation[2]);
        if (distance < radius[i] + radius[j] + o.skin) partners.push_back(j);
      }
    }
    std::sort(partners.begin() + first, partners.end());
    counts[i - begin] = static_cast<int32_t>(partners.size() - first);
  }
}

template <typename T>
void search_member(ffi::ThreadPool& pool, const SearchOperands<T>& o, int64_t member) {
  const int64_t n = o.particles, capacity = o.capacity;
  const CellList list = cell_list(o.cell + member * n, n, o.cells);
  const int64_t blocks = (n + kBlockParticles - 1) / kBlockParticles;
  std::vector<std::vector<int32_t>> partners(blocks), counts(blocks);
  run_items(pool, blocks, [&](int64_t block) {
    const int64_t begin = block * kBlockParticles, end = std::min(n, begin + kBlockParticles);
    counts[block].assign(end - begin, 0);
    partners[block].reserve(8 * (end - begin));
    search_block(o, member, list, begin, end, partners[block], counts[block]);
  });
  int32_t* pairs = o.pairs + member * 2 * capacity;
  int64_t* keys = o.keys + member * capacity;
  int64_t written = 0;
  for (int64_t block = 0; block < blocks; ++block) {
    const int64_t begin = block * kBlockParticles;
    size_t next = 0;
    for (size_t l = 0; l < counts[block].size(); ++l) {
      const int64_t i = begin + static_cast<int64_t>(l);
      for (int32_t c = 0; c < counts[block][l]; ++c, ++next, ++written) {
        if (written >= capacity) continue;  // counted, not written: the host grows the list and redoes the chunk
        const int32_t j = partners[block][next];
        pairs[2 * written] = static_cast<int32_t>(i);
        pairs[2 * written + 1] = j;
        keys[written] = i * n + j;
      }
    }
  }
  for (int64_t slot = std::min(written, capacity); slot < capacity; ++slot) {
    pairs[2 * slot] = pairs[2 * slot + 1] = static_cast<int32_t>(n);
    keys[slot] = n * n;
  }
  o.needed_pairs[member] = static_cast<int32_t>(std::min<int64_t>(written, INT32_MAX));
  o.needed_per_cell[member] = list.largest;
}

template <typename T>
ffi::Error run_search(ffi::ThreadPool& pool, ffi::AnyBuffer space, ffi::AnyBuffer position, ffi::AnyBuffer radius,
                      ffi::AnyBuffer fixed, ffi::AnyBuffer cell, ffi::AnyBuffer neighbours,
                      ffi::Result<ffi::AnyBuffer> pairs, ffi::Result<ffi::AnyBuffer> keys,
                      ffi::Result<ffi::AnyBuffer> needed_pairs, ffi::Result<ffi::AnyBuffer> needed_per_cell,
                      int64_t space_kind, double skin_m) {
  const auto position_shape = position.dimensions();
  const auto table_shape = neighbours.dimensions();
  const int64_t members = needed_pairs->element_count();
  const int64_t particles = position_shape.size() >= 2 ? position_shape[position_shape.size() - 2] : 0;
  const int64_t row_width = table_shape.size() >= 2 ? table_shape[table_shape.size() - 1] : 0;
  const int64_t cells = members > 0 && row_width > 0 ? neighbours.element_count() / (members * row_width) : 0;
  const int64_t capacity = members > 0 ? keys->element_count() / members : 0;
  const bool consistent =
      members > 0 && particles > 0 && cells > 0 && space.element_count() == members * kSpaceParameterCount &&
      position.element_count() == members * particles * 3 && radius.element_count() == members * particles &&
      fixed.element_count() == members * particles && cell.element_count() == members * particles &&
      neighbours.element_count() == members * cells * row_width && pairs->element_count() == 2 * members * capacity &&
      needed_per_cell->element_count() == members && fixed.element_type() == ffi::DataType::PRED &&
      cell.element_type() == ffi::DataType::S32 && neighbours.element_type() == ffi::DataType::S32 &&
      pairs->element_type() == ffi::DataType::S32 && keys->element_type() == ffi::DataType::S64 &&
      particles < (int64_t(1) << 31) / 2 && space_kind >= 0 && space_kind <= 2;
  if (!consistent) return ffi::Error::InvalidArgument("jdem contact search: inconsistent operand shapes or types");
  const int32_t* cell_data = cell.typed_data<int32_t>();
  for (int64_t i = 0; i < members * particles; ++i) {
    if (cell_data[i] < 0 || cell_data[i] >= cells) {
      return ffi::Error::InvalidArgument("jdem contact search: a particle's cell index is outside the grid");
    }
  }
  const SearchOperands<T> o{space.typed_data<T>(),
                            position.typed_data<T>(),
                            radius.typed_data<T>(),
                            fixed.typed_data<bool>(),
                            cell_data,
                            neighbours.typed_data<int32_t>(),
                            pairs->typed_data<int32_t>(),
                            keys->typed_data<int64_t>(),
                            needed_pairs->typed_data<int32_t>(),
                            needed_per_cell->typed_data<int32_t>(),
                            members,
                            particles,
                            cells,
                            row_width,
                            capacity,
                            space_kind,
                            static_cast<T>(skin_m)};
  for (int64_t member = 0; member < members; ++member) search_member(pool, o, member);
  return ffi::Error::Success();
}

ffi::Error dispatch_search(ffi::ThreadPool pool, ffi::AnyBuffer space, ffi::AnyBuffer position, ffi::AnyBuffer radius,
                           ffi::AnyBuffer fixed, ffi::AnyBuffer cell, ffi::AnyBuffer neighbours,
                           ffi::Result<ffi::AnyBuffer> pairs, ffi::Result<ffi::AnyBuffer> keys,
                           ffi::Result<ffi::AnyBuffer> needed_pairs, ffi::Result<ffi::AnyBuffer> needed_per_cell,
                           int64_t space_kind, double skin_m) {
  return with_float_type(position.element_type(), "jdem contact search", [&](auto zero) {
    return run_search<decltype(zero)>(pool, space, position, radius, fixed, cell, neighbours, pairs, keys,
                                      needed_pairs, needed_per_cell, space_kind, skin_m);
  });
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JdemContactSearch, dispatch_search,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()  // space
                                  .Arg<ffi::AnyBuffer>()  // position
                                  .Arg<ffi::AnyBuffer>()  // radius
                                  .Arg<ffi::AnyBuffer>()  // fixed
                                  .Arg<ffi::AnyBuffer>()  // cell
                                  .Arg<ffi::AnyBuffer>()  // neighbours
                                  .Ret<ffi::AnyBuffer>()  // pairs
                                  .Ret<ffi::AnyBuffer>()  // keys
                                  .Ret<ffi::AnyBuffer>()  // needed_pairs
                                  .Ret<ffi::AnyBuffer>()  // needed_per_cell
                                  .Attr<int64_t>("space_kind")
                                  .Attr<double>("skin_m"));
