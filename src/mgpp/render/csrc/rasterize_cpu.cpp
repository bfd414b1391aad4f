// CPU 3D Gaussian splatting: EWA projection (the same math as mgpp/render/projection.py, at the end of
// this file) and rasterization of the projected 2D Gaussians, each with a hand-written backward.
// The rule per pixel matches mgpp/render/torch_backend.py exactly:
//   sigma = 0.5 * (a dx^2 + c dy^2) + b dx dy,  d = mean2d - pixel_centre (pixel centre = index + 0.5)
//   alpha = min(ALPHA_MAX, opacity * exp(-sigma)); skipped if sigma < 0 or alpha < ALPHA_MIN
//   front to back by view depth; a pixel stops (exclusive) when T * (1 - alpha) <= T_MIN.
//
// Speed notes (2-core laptop CPUs are the target):
//   * Denormals are flushed to zero in every worker: transmittance underflow otherwise costs 3-4x.
//   * Loops are Gaussian-outer / pixel-inner within a tile so the channel loop is contiguous, and
//     each Gaussian only visits, row by row, the chord of its ellipse where alpha can reach ALPHA_MIN
//     (everything outside has alpha < ALPHA_MIN and would be skipped anyway), without calling exp
//     where sigma already rules that out.
//   * A tile stops as soon as all its pixels are done (the T_MIN early stop).
//   * Depth order by an O(n) radix sort; tile lists built once in forward and handed to backward.
//   * Forward logs each contributing (pixel, Gaussian) pair's alpha and transmittance when a gradient
//     is needed, so backward walks only those pairs: no exp, no footprint walk, no division.
//   * Channel counts up to 9 are compile-time constants (about 2x faster backward than a runtime K).
//   * Backward writes one gradient record per (tile, Gaussian) pair with no sharing between
//     threads, then sums the records per Gaussian in a fixed order: results are deterministic.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <type_traits>
#include <vector>

#if defined(__x86_64__) || defined(_M_X64)
#include <xmmintrin.h>
#include <pmmintrin.h>
static inline void flush_denormals() {
  _MM_SET_FLUSH_ZERO_MODE(_MM_FLUSH_ZERO_ON);
  _MM_SET_DENORMALS_ZERO_MODE(_MM_DENORMALS_ZERO_ON);
}
#else
static inline void flush_denormals() {}
#endif

#ifdef _OPENMP
#include <omp.h>
#else
static inline int omp_get_thread_num() { return 0; }
#endif

namespace {

struct Constants {
  double alpha_min;  // skip a Gaussian at a pixel below this alpha (1/255)
  double alpha_max;  // clamp alpha so transmittance never hits zero (0.99)
  double t_min;      // pixel done once transmittance would drop to this (1e-4)
};

// Per-camera tile lists: Gaussians sorted by depth, then bucketed per tile (CSR layout).
struct TileLists {
  std::vector<int32_t> offsets;  // [n_tiles + 1]
  std::vector<int32_t> ids;      // [n_pairs] Gaussian index, depth order within each tile
};

// Read-only view of one camera's lists: from a fresh TileLists, or from the tensors forward returned
// (backward reuses them instead of sorting again).
struct TileView {
  const int32_t* offsets;
  const int32_t* ids;
  int n_tiles;
  int64_t n_ids;
  TileView(const TileLists& l)
      : offsets(l.offsets.data()), ids(l.ids.data()), n_tiles(int(l.offsets.size()) - 1), n_ids(int64_t(l.ids.size())) {}
  TileView(const int32_t* o, const int32_t* i, int n) : offsets(o), ids(i), n_tiles(n), n_ids(o[n]) {}
};

// Live Gaussians (radii > 0) in increasing depth. Live depths are > near_plane > 0, and the bits of
// positive IEEE floats sort like unsigned integers, so a stable LSD radix sort (16-bit digits) on the
// bits does it in O(n); stability keeps equal depths in index order, torch.sort(stable=True)'s rule.
template <typename scalar_t>
std::vector<int32_t> depth_order(const scalar_t* depths, const int32_t* radii, int64_t n) {
  using Key = std::conditional_t<sizeof(scalar_t) == 4, uint32_t, uint64_t>;
  std::vector<Key> keys, keys2;
  std::vector<int32_t> ids, ids2;
  keys.reserve(n), ids.reserve(n);
  for (int64_t g = 0; g < n; ++g)
    if (radii[2 * g] > 0 && radii[2 * g + 1] > 0) {
      Key k;
      std::memcpy(&k, depths + g, sizeof(Key));
      keys.push_back(k), ids.push_back(static_cast<int32_t>(g));
    }
  const size_t m = keys.size();
  keys2.resize(m), ids2.resize(m);
  std::vector<uint32_t> count(1 << 16);
  for (int shift = 0; shift < int(8 * sizeof(Key)); shift += 16) {
    std::fill(count.begin(), count.end(), 0u);
    for (size_t k = 0; k < m; ++k) ++count[(keys[k] >> shift) & 0xFFFF];
    if (m && count[(keys[0] >> shift) & 0xFFFF] == m) continue;  // all share this digit: nothing moves
    uint32_t sum = 0;
    for (auto& c : count) sum += c, c = sum - c;  // exclusive prefix sum: first slot per digit
    for (size_t k = 0; k < m; ++k) {
      const uint32_t slot = count[(keys[k] >> shift) & 0xFFFF]++;
      keys2[slot] = keys[k], ids2[slot] = ids[k];
    }
    keys.swap(keys2), ids.swap(ids2);
  }
  return ids;
}

template <typename scalar_t>
TileLists bin_gaussians(const scalar_t* means2d, const int32_t* radii, const scalar_t* depths, int64_t n,
                        int tiles_x, int tiles_y, int tile_size) {
  const std::vector<int32_t> order = depth_order(depths, radii, n);

  const int n_tiles = tiles_x * tiles_y;
  TileLists lists;
  lists.offsets.assign(n_tiles + 1, 0);
  std::vector<int32_t> rect(order.size() * 4);
  for (size_t k = 0; k < order.size(); ++k) {
    const int32_t g = order[k];
    const double mx = means2d[2 * g], my = means2d[2 * g + 1];
    const double rx = radii[2 * g], ry = radii[2 * g + 1];
    // Same tile footprint as gsplat's isect_tiles: [floor((m - r) / ts), ceil((m + r) / ts)).
    const int x0 = std::clamp(static_cast<int>(std::floor((mx - rx) / tile_size)), 0, tiles_x);
    const int x1 = std::clamp(static_cast<int>(std::ceil((mx + rx) / tile_size)), 0, tiles_x);
    const int y0 = std::clamp(static_cast<int>(std::floor((my - ry) / tile_size)), 0, tiles_y);
    const int y1 = std::clamp(static_cast<int>(std::ceil((my + ry) / tile_size)), 0, tiles_y);
    rect[4 * k] = x0, rect[4 * k + 1] = x1, rect[4 * k + 2] = y0, rect[4 * k + 3] = y1;
    for (int ty = y0; ty < y1; ++ty)
      for (int tx = x0; tx < x1; ++tx) lists.offsets[ty * tiles_x + tx + 1]++;
  }
  std::partial_sum(lists.offsets.begin(), lists.offsets.end(), lists.offsets.begin());
  lists.ids.resize(lists.offsets[n_tiles]);
  std::vector<int32_t> fill(lists.offsets.begin(), lists.offsets.end() - 1);
  for (size_t k = 0; k < order.size(); ++k)
    for (int ty = rect[4 * k + 2]; ty < rect[4 * k + 3]; ++ty)
      for (int tx = rect[4 * k]; tx < rect[4 * k + 1]; ++tx) lists.ids[fill[ty * tiles_x + tx]++] = order[k];
  return lists;
}

// Pixel rectangle [x0, x1) x [y0, y1) of a Gaussian clipped to a tile: pixels whose centre is within
// the Gaussian's radius of its mean.
struct Span {
  int x0, x1, y0, y1;
};

template <typename scalar_t>
inline Span pixel_span(scalar_t mx, scalar_t my, int32_t rx, int32_t ry, int tx0, int ty0, int tx1, int ty1) {
  Span s;
  s.x0 = std::max(tx0, static_cast<int>(std::ceil(mx - rx - 0.5)));
  s.x1 = std::min(tx1, static_cast<int>(std::floor(mx + rx - 0.5)) + 1);
  s.y0 = std::max(ty0, static_cast<int>(std::ceil(my - ry - 0.5)));
  s.y1 = std::min(ty1, static_cast<int>(std::floor(my + ry - 0.5)) + 1);
  return s;
}

// Largest sigma at which a Gaussian of this opacity can still reach alpha_min (alpha = op * exp(-sigma)),
// widened slightly so rounding never drops a pixel the exact per-pixel test would keep.
template <typename scalar_t>
inline scalar_t sigma_limit(scalar_t op, scalar_t alpha_min) {
  const double s = std::log(std::max(static_cast<double>(op) / alpha_min, 1.0));
  return static_cast<scalar_t>(s * (1 + 1e-3) + 1e-3);
}

// Per-row pixel columns [x0, x1) whose centres satisfy sigma <= s_max: the chord of the footprint
// ellipse, so the inner loop skips the bounding-box corners. Per-Gaussian terms are precomputed in
// double (the products of float inputs are exact there, so thin ellipses keep their full chord).
struct Chord {
  double mx, b_over_a, inv_a, k1, k2;  // disc(dy) = k1 dy^2 + k2; centre = mx + b/a dy; half = sqrt(disc)/a
  double s_max;                        // sigma_limit of the Gaussian's opacity

  Chord() = default;
  template <typename scalar_t>
  Chord(scalar_t mean_x, scalar_t a, scalar_t b, scalar_t c, scalar_t smax)
      : mx(mean_x), b_over_a(a > 0 ? double(b) / a : 0.0), inv_a(a > 0 ? 1.0 / a : 0.0),
        k1(double(b) * b - double(a) * c), k2(a > 0 ? 2.0 * a * smax : -1.0), s_max(smax) {}

  // 0.5 a dx^2 + b dy dx + 0.5 c dy^2 <= s_max with dx = mx - (x + 0.5), solved for x.
  inline void row(double dy, int lo, int hi, int& x0, int& x1) const {
    const double disc = k1 * dy * dy + k2;
    if (disc < 0) {
      x0 = x1 = lo;
      return;
    }
    const double half = std::sqrt(disc) * inv_a, centre = mx + b_over_a * dy - 0.5;
    x0 = std::max(lo, static_cast<int>(std::ceil(centre - half)));
    x1 = std::min(hi, static_cast<int>(std::floor(centre + half)) + 1);
  }
};

// One Chord per live Gaussian of a camera, computed once (a Gaussian appears in several tiles).
template <typename scalar_t>
std::vector<Chord> make_chords(const scalar_t* means2d, const scalar_t* conics, const scalar_t* opac,
                               const int32_t* radii, int64_t n, scalar_t alpha_min, int n_threads) {
  std::vector<Chord> chords(n);
#pragma omp parallel for schedule(static) num_threads(n_threads)
  for (int64_t g = 0; g < n; ++g)
    if (radii[2 * g] > 0)
      chords[g] = Chord(means2d[2 * g], conics[3 * g], conics[3 * g + 1], conics[3 * g + 2], sigma_limit(opac[g], alpha_min));
  return chords;
}

// What forward remembers for backward, per camera: every contributing (Gaussian, pixel) pair as
// (pixel index within its tile, unclamped alpha, transmittance before the Gaussian), grouped by tile
// list entry (pairs of entry e are [entry_off[e], entry_off[e + 1])). Backward then needs no exp, no
// footprint walk and no division to undo the compositing.
template <typename scalar_t>
struct PairLog {
  std::vector<int64_t> entry_off;  // [n_ids + 1]
  // Where each tile's pairs sit until they are copied out: (worker buffer, first value, value count).
  // Worker buffers are thread_local and keep their capacity, so steady-state training allocates nothing.
  std::vector<const scalar_t*> tile_buf;  // filled after the tile loop (buffers may move while growing)
  std::vector<int> tile_worker;
  std::vector<size_t> tile_first, tile_count;
};

// Append-only buffer whose capacity is checked once per row, not once per value.
template <typename scalar_t>
struct PairBuffer {
  std::vector<scalar_t> data;
  size_t n = 0;
  inline scalar_t* room(size_t values) {  // pointer to `values` free slots
    if (n + values > data.size()) data.resize(std::max(2 * data.size(), n + values + 4096));
    return data.data() + n;
  }
};

template <typename scalar_t>
PairBuffer<scalar_t>& worker_pair_buffer() {
  static thread_local PairBuffer<scalar_t> buf;
  return buf;
}

// KC > 0 fixes the channel count at compile time (unrolled, vectorized channel loops); 0 = any count.
template <typename scalar_t, int KC>
void forward_camera(const scalar_t* means2d, const scalar_t* conics, const scalar_t* opac, const scalar_t* feats,
                    const int32_t* radii, const TileView& lists, int64_t k_dyn, int width, int height,
                    int tile_size, int tiles_x, const Constants& cst, scalar_t* out, scalar_t* t_out,
                    PairLog<scalar_t>& log, bool record, int64_t n_gauss, int n_threads) {
  const int64_t k_ch = KC > 0 ? KC : k_dyn;
  const int n_tiles = lists.n_tiles;
  const scalar_t alpha_min = cst.alpha_min, alpha_max = cst.alpha_max, t_min = cst.t_min;
  const std::vector<Chord> chords = make_chords(means2d, conics, opac, radii, n_gauss, alpha_min, n_threads);
  if (record) {
    log.entry_off.assign(lists.n_ids + 1, 0);  // per-entry counts first, offsets at the end
    log.tile_buf.assign(n_tiles, nullptr), log.tile_worker.assign(n_tiles, 0);
    log.tile_first.assign(n_tiles, 0), log.tile_count.assign(n_tiles, 0);
  }
  std::vector<PairBuffer<scalar_t>*> workers(std::max(n_threads, 1), nullptr);
#pragma omp parallel num_threads(n_threads)
  {
    flush_denormals();
    PairBuffer<scalar_t>& rec = worker_pair_buffer<scalar_t>();
    rec.n = 0;
    const int worker = omp_get_thread_num();
#pragma omp critical
    workers[worker] = &rec;
    const int npix = tile_size * tile_size;
    std::vector<scalar_t> T(npix), acc(npix * k_ch);
    std::vector<uint8_t> done(npix);
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < n_tiles; ++tile) {
      const int tx0 = (tile % tiles_x) * tile_size, ty0 = (tile / tiles_x) * tile_size;
      const int tx1 = std::min(tx0 + tile_size, width), ty1 = std::min(ty0 + tile_size, height);
      const int n_live = (tx1 - tx0) * (ty1 - ty0);
      std::fill(T.begin(), T.end(), scalar_t(1));
      std::fill(acc.begin(), acc.end(), scalar_t(0));
      std::fill(done.begin(), done.end(), 0);
      const size_t tile_first = rec.n;
      int n_done = 0;
      const int start = lists.offsets[tile], end = lists.offsets[tile + 1];
      for (int e = start; e < end && n_done < n_live; ++e) {
        const int32_t g = lists.ids[e];
        const size_t before = rec.n;
        const scalar_t mx = means2d[2 * g], my = means2d[2 * g + 1];
        const scalar_t a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2];
        const scalar_t op = opac[g];
        const Chord& chord = chords[g];
        const scalar_t s_max = static_cast<scalar_t>(chord.s_max);
        const scalar_t* f = feats + g * k_ch;
        const Span s = pixel_span(mx, my, radii[2 * g], radii[2 * g + 1], tx0, ty0, tx1, ty1);
        for (int y = s.y0; y < s.y1; ++y) {
          const scalar_t dy = my - (y + scalar_t(0.5));
          int x0, x1;
          chord.row(dy, s.x0, s.x1, x0, x1);
          scalar_t* w_rec = record && x1 > x0 ? rec.room(3 * size_t(x1 - x0)) : nullptr;
          for (int x = x0; x < x1; ++x) {
            const int i = (y - ty0) * tile_size + (x - tx0);
            if (done[i]) continue;
            const scalar_t dx = mx - (x + scalar_t(0.5));
            const scalar_t sigma = scalar_t(0.5) * (a * dx * dx + c * dy * dy) + b * dx * dy;
            if (sigma < 0 || sigma > s_max) continue;  // s_max: alpha would be < alpha_min, skip the exp
            const scalar_t raw = op * std::exp(-sigma);
            const scalar_t alpha = std::min(alpha_max, raw);
            if (alpha < alpha_min) continue;
            const scalar_t next_t = T[i] * (1 - alpha);
            if (next_t <= t_min) {
              done[i] = 1;
              ++n_done;
              continue;
            }
            const scalar_t w = alpha * T[i];
            scalar_t* ai = acc.data() + i * k_ch;
#pragma omp simd
            for (int64_t k = 0; k < k_ch; ++k) ai[k] += w * f[k];
            if (record) w_rec[0] = scalar_t(i), w_rec[1] = raw, w_rec[2] = T[i], w_rec += 3, rec.n += 3;
            T[i] = next_t;
          }
        }
        if (record) log.entry_off[e + 1] = static_cast<int64_t>((rec.n - before) / 3);
      }
      if (record) log.tile_worker[tile] = worker, log.tile_first[tile] = tile_first, log.tile_count[tile] = rec.n - tile_first;
      for (int y = ty0; y < ty1; ++y)
        for (int x = tx0; x < tx1; ++x) {
          const int i = (y - ty0) * tile_size + (x - tx0);
          const int64_t p = static_cast<int64_t>(y) * width + x;
          t_out[p] = T[i];
          std::copy(acc.data() + i * k_ch, acc.data() + (i + 1) * k_ch, out + p * k_ch);
        }
    }
  }
  if (!record) return;
  std::partial_sum(log.entry_off.begin(), log.entry_off.end(), log.entry_off.begin());
  for (int tile = 0; tile < n_tiles; ++tile)
    if (log.tile_count[tile]) log.tile_buf[tile] = workers[log.tile_worker[tile]]->data.data();
}

// Gradient record per (tile, Gaussian) pair: d mean2d (2), d conic (3), d opacity (1), d features (K).
template <typename scalar_t, int KC>
void backward_camera(const scalar_t* means2d, const scalar_t* conics, const scalar_t* opac, const scalar_t* feats,
                     const TileView& lists, const scalar_t* pairs, const int64_t* entry_off, int64_t k_dyn, int width,
                     int height, int tile_size, int tiles_x, const Constants& cst, const scalar_t* t_final,
                     const scalar_t* g_out, const scalar_t* g_t, scalar_t* g_means2d, scalar_t* g_conics,
                     scalar_t* g_opac, scalar_t* g_feats, int n_threads) {
  const int64_t k_ch = KC > 0 ? KC : k_dyn;
  const int n_tiles = lists.n_tiles;
  const int64_t rec = 6 + k_ch;
  std::vector<scalar_t> records(static_cast<size_t>(lists.n_ids) * rec, scalar_t(0));
  const scalar_t alpha_max = cst.alpha_max;
#pragma omp parallel num_threads(n_threads)
  {
    flush_denormals();
    const int npix = tile_size * tile_size;
    std::vector<scalar_t> S(npix * k_ch), G(npix * k_ch), gTT(npix);
    std::vector<scalar_t> gf_store(k_ch);
    scalar_t* __restrict__ gf = gf_store.data();
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < n_tiles; ++tile) {
      const int tx0 = (tile % tiles_x) * tile_size, ty0 = (tile / tiles_x) * tile_size;
      const int tx1 = std::min(tx0 + tile_size, width), ty1 = std::min(ty0 + tile_size, height);
      for (int y = ty0; y < ty1; ++y)
        for (int x = tx0; x < tx1; ++x) {
          const int i = (y - ty0) * tile_size + (x - tx0);
          const int64_t p = static_cast<int64_t>(y) * width + x;
          gTT[i] = g_t[p] * t_final[p];  // dL/dT_final * T_final, reused for every Gaussian of the pixel
          std::copy(g_out + p * k_ch, g_out + (p + 1) * k_ch, G.data() + i * k_ch);
          std::fill(S.data() + i * k_ch, S.data() + (i + 1) * k_ch, scalar_t(0));
        }
      const int start = lists.offsets[tile], end = lists.offsets[tile + 1];
      for (int e = end - 1; e >= start; --e) {  // back to front
        if (entry_off[e] == entry_off[e + 1]) continue;
        const int32_t g = lists.ids[e];
        const scalar_t mx = means2d[2 * g], my = means2d[2 * g + 1];
        const scalar_t a = conics[3 * g], b = conics[3 * g + 1], c = conics[3 * g + 2];
        const scalar_t op = opac[g];
        const scalar_t* f = feats + g * k_ch;
        scalar_t gmx = 0, gmy = 0, ga = 0, gb = 0, gc = 0, gop = 0;
        std::fill(gf, gf + k_ch, scalar_t(0));
        for (int64_t q = entry_off[e]; q < entry_off[e + 1]; ++q) {
          const int i = static_cast<int>(pairs[3 * q]);
          const scalar_t raw = pairs[3 * q + 1], t_before = pairs[3 * q + 2];
          const scalar_t dx = mx - (tx0 + i % tile_size + scalar_t(0.5));
          const scalar_t dy = my - (ty0 + i / tile_size + scalar_t(0.5));
          const scalar_t alpha = std::min(alpha_max, raw);
          const scalar_t one_minus = 1 - alpha;
          const scalar_t w = alpha * t_before;
          const scalar_t* gi = G.data() + i * k_ch;
          scalar_t* si = S.data() + i * k_ch;
          scalar_t dot = 0;
          // simd reduction: lets the compiler split the sum (no serial FMA chain); results stay
          // deterministic (same code path every call) and within rounding of the serial sum.
#pragma omp simd reduction(+ : dot)
          for (int64_t k = 0; k < k_ch; ++k) dot += gi[k] * (f[k] - si[k]);
#pragma omp simd
          for (int64_t k = 0; k < k_ch; ++k) {
            gf[k] += w * gi[k];
            si[k] = alpha * f[k] + one_minus * si[k];
          }
          if (raw >= alpha_max) continue;  // clamped: alpha does not depend on opacity or shape
          const scalar_t g_alpha = t_before * dot - gTT[i] / one_minus;
          gop += raw / op * g_alpha;  // d alpha / d opacity = exp(-sigma) = raw / opacity
          const scalar_t g_sigma = -raw * g_alpha;
          ga += g_sigma * scalar_t(0.5) * dx * dx;
          gb += g_sigma * dx * dy;
          gc += g_sigma * scalar_t(0.5) * dy * dy;
          gmx += g_sigma * (a * dx + b * dy);
          gmy += g_sigma * (b * dx + c * dy);
        }
        scalar_t* r = records.data() + static_cast<int64_t>(e) * rec;
        r[0] = gmx, r[1] = gmy, r[2] = ga, r[3] = gb, r[4] = gc, r[5] = gop;
        for (int64_t k = 0; k < k_ch; ++k) r[6 + k] = gf[k];
      }
    }
  }
  // Fixed-order reduction of the pair records into per-Gaussian gradients.
  for (int64_t e = 0; e < lists.n_ids; ++e) {
    const int32_t g = lists.ids[e];
    const scalar_t* r = records.data() + e * rec;
    g_means2d[2 * g] += r[0], g_means2d[2 * g + 1] += r[1];
    g_conics[3 * g] += r[2], g_conics[3 * g + 1] += r[3], g_conics[3 * g + 2] += r[4];
    g_opac[g] += r[5];
    for (int64_t k = 0; k < k_ch; ++k) g_feats[g * k_ch + k] += r[6 + k];
  }
}

// Calls fn(std::integral_constant<int, KC>) with KC = k for the common channel counts, else KC = 0.
template <typename Fn>
void with_channels(int64_t k, Fn&& fn) {
  switch (k) {
    case 2: return fn(std::integral_constant<int, 2>());
    case 3: return fn(std::integral_constant<int, 3>());
    case 4: return fn(std::integral_constant<int, 4>());
    case 5: return fn(std::integral_constant<int, 5>());
    case 6: return fn(std::integral_constant<int, 6>());
    case 7: return fn(std::integral_constant<int, 7>());
    case 8: return fn(std::integral_constant<int, 8>());
    case 9: return fn(std::integral_constant<int, 9>());
    default: return fn(std::integral_constant<int, 0>());
  }
}

void check_inputs(const torch::Tensor& means2d, const torch::Tensor& conics, const torch::Tensor& opac,
                  const torch::Tensor& feats, const torch::Tensor& radii, const torch::Tensor& depths) {
  TORCH_CHECK(means2d.device().is_cpu(), "rasterize_cpu: tensors must be on the CPU");
  TORCH_CHECK(means2d.dim() == 3 && means2d.size(2) == 2, "rasterize_cpu: means2d must be [B, N, 2]");
  const auto B = means2d.size(0), N = means2d.size(1);
  TORCH_CHECK(conics.sizes() == torch::IntArrayRef({B, N, 3}), "rasterize_cpu: conics must be [B, N, 3]");
  TORCH_CHECK(opac.sizes() == torch::IntArrayRef({B, N}), "rasterize_cpu: opacities must be [B, N]");
  TORCH_CHECK(feats.dim() == 3 && feats.size(0) == B && feats.size(1) == N, "rasterize_cpu: features must be [B, N, K]");
  TORCH_CHECK(radii.sizes() == torch::IntArrayRef({B, N, 2}) && radii.scalar_type() == torch::kInt32,
              "rasterize_cpu: radii must be int32 [B, N, 2]");
  TORCH_CHECK(depths.sizes() == torch::IntArrayRef({B, N}), "rasterize_cpu: depths must be [B, N]");
  for (const auto* t : {&conics, &opac, &feats, &depths})
    TORCH_CHECK(t->scalar_type() == means2d.scalar_type(), "rasterize_cpu: float tensors must share a dtype");
  for (const auto* t : {&means2d, &conics, &opac, &feats, &radii, &depths})
    TORCH_CHECK(t->is_contiguous(), "rasterize_cpu: tensors must be contiguous");
}

}  // namespace

// Returns (features [B,H,W,K], T_final [B,H,W], tile_offsets [B, n_tiles + 1] int32, tile_ids [sum of
// entries] int32, tile_base [B + 1] int64, pairs [P, 3], entry_off [sum of entries + B] int64): everything
// after T_final goes back in to backward.
std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opac,
                                             torch::Tensor feats, torch::Tensor radii, torch::Tensor depths,
                                             int64_t width, int64_t height, int64_t tile_size, double alpha_min,
                                             double alpha_max, double t_min, bool record, int64_t n_threads) {
  check_inputs(means2d, conics, opac, feats, radii, depths);
  const auto B = means2d.size(0), N = means2d.size(1), K = feats.size(2);
  const int tiles_x = (width + tile_size - 1) / tile_size, tiles_y = (height + tile_size - 1) / tile_size;
  auto out = torch::empty({B, height, width, K}, feats.options());  // every pixel is written by its tile
  auto t_out = torch::empty({B, height, width}, feats.options());
  const int n_tiles = tiles_x * tiles_y;
  auto tile_offsets = torch::zeros({B, n_tiles + 1}, torch::dtype(torch::kInt32));
  auto tile_base = torch::zeros({B + 1}, torch::dtype(torch::kInt64));
  int64_t* base = tile_base.data_ptr<int64_t>();
  std::vector<std::vector<int32_t>> all_ids(B);
  torch::Tensor pairs, entry_off;
  const Constants cst{alpha_min, alpha_max, t_min};
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "rasterize_forward", [&] {
    std::vector<PairLog<scalar_t>> logs(B);
    std::vector<torch::Tensor> camera_pairs(B);
    for (int64_t bi = 0; bi < B; ++bi) {
      auto lists = bin_gaussians(means2d.data_ptr<scalar_t>() + bi * N * 2, radii.data_ptr<int32_t>() + bi * N * 2,
                                 depths.data_ptr<scalar_t>() + bi * N, N, tiles_x, tiles_y, tile_size);
      std::copy(lists.offsets.begin(), lists.offsets.end(), tile_offsets.data_ptr<int32_t>() + bi * (n_tiles + 1));
      base[bi + 1] = base[bi] + int64_t(lists.ids.size());
      with_channels(K, [&](auto kc) {
        forward_camera<scalar_t, decltype(kc)::value>(
            means2d.data_ptr<scalar_t>() + bi * N * 2, conics.data_ptr<scalar_t>() + bi * N * 3,
            opac.data_ptr<scalar_t>() + bi * N, feats.data_ptr<scalar_t>() + bi * N * K,
            radii.data_ptr<int32_t>() + bi * N * 2, TileView(lists), K, width, height, tile_size, tiles_x, cst,
            out.data_ptr<scalar_t>() + bi * height * width * K, t_out.data_ptr<scalar_t>() + bi * height * width,
            logs[bi], record, N, n_threads);
      });
      all_ids[bi] = std::move(lists.ids);
      if (record) {  // copy this camera's pairs out before the next camera reuses the worker buffers
        int64_t n = 0;
        for (size_t t = 0; t < logs[bi].tile_count.size(); ++t) n += logs[bi].tile_count[t];
        camera_pairs[bi] = torch::empty({n / 3, 3}, feats.options());
        scalar_t* dst = camera_pairs[bi].data_ptr<scalar_t>();
        for (size_t t = 0; t < logs[bi].tile_count.size(); ++t)
          if (logs[bi].tile_count[t])
            dst = std::copy_n(logs[bi].tile_buf[t] + logs[bi].tile_first[t], logs[bi].tile_count[t], dst);
      }
    }
    if (!record) {
      pairs = torch::empty({0, 3}, feats.options());
      entry_off = torch::empty({0}, torch::dtype(torch::kInt64));
      return;
    }
    // Camera b's entries occupy entry_off[base[b] + b .. base[b + 1] + b] (n_ids + 1 values each), its
    // pairs start at pair row pair_base(b) = sum of earlier cameras' pair counts (entry_off is per camera).
    pairs = B == 1 ? camera_pairs[0] : torch::cat(camera_pairs, 0);
    entry_off = torch::empty({base[B] + B}, torch::dtype(torch::kInt64));
    int64_t row = 0;
    for (int64_t bi = 0; bi < B; ++bi) {
      int64_t* eo = entry_off.data_ptr<int64_t>() + base[bi] + bi;
      for (size_t k = 0; k < logs[bi].entry_off.size(); ++k) eo[k] = logs[bi].entry_off[k] + row;
      row += logs[bi].entry_off.back();
    }
  });
  auto tile_ids = torch::empty({base[B]}, torch::dtype(torch::kInt32));
  for (int64_t bi = 0; bi < B; ++bi)
    std::copy(all_ids[bi].begin(), all_ids[bi].end(), tile_ids.data_ptr<int32_t>() + base[bi]);
  return {out, t_out, tile_offsets, tile_ids, tile_base, pairs, entry_off};
}

// Returns gradients (means2d [B,N,2], conics [B,N,3], opacities [B,N], features [B,N,K]) from those of
// forward's (features, T_final), using the tile lists and pair log forward returned.
std::vector<torch::Tensor> rasterize_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opac,
                                              torch::Tensor feats, torch::Tensor radii, torch::Tensor depths,
                                              torch::Tensor t_final, torch::Tensor grad_out, torch::Tensor grad_t,
                                              torch::Tensor tile_offsets, torch::Tensor tile_ids, torch::Tensor tile_base,
                                              torch::Tensor pairs, torch::Tensor entry_off, int64_t width,
                                              int64_t height, int64_t tile_size, double alpha_min, double alpha_max,
                                              double t_min, int64_t n_threads) {
  check_inputs(means2d, conics, opac, feats, radii, depths);
  const auto B = means2d.size(0), N = means2d.size(1), K = feats.size(2);
  TORCH_CHECK(grad_out.sizes() == torch::IntArrayRef({B, height, width, K}) && grad_out.is_contiguous(),
              "rasterize_cpu: grad of features must be contiguous [B, H, W, K]");
  TORCH_CHECK(grad_t.sizes() == torch::IntArrayRef({B, height, width}) && grad_t.is_contiguous(),
              "rasterize_cpu: grad of transmittance must be contiguous [B, H, W]");
  const int tiles_x = (width + tile_size - 1) / tile_size, tiles_y = (height + tile_size - 1) / tile_size;
  const int n_tiles = tiles_x * tiles_y;
  TORCH_CHECK(tile_offsets.sizes() == torch::IntArrayRef({B, n_tiles + 1}) && tile_base.size(0) == B + 1,
              "rasterize_cpu: tile lists do not match the image size");
  TORCH_CHECK(pairs.scalar_type() == feats.scalar_type() && entry_off.size(0) == tile_base[B].item<int64_t>() + B,
              "rasterize_cpu: pair log does not match the tile lists");
  auto g_means2d = torch::zeros_like(means2d), g_conics = torch::zeros_like(conics);
  auto g_opac = torch::zeros_like(opac), g_feats = torch::zeros_like(feats);
  const int64_t* base = tile_base.data_ptr<int64_t>();
  const Constants cst{alpha_min, alpha_max, t_min};
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "rasterize_backward", [&] {
    for (int64_t bi = 0; bi < B; ++bi) {
      const TileView lists(tile_offsets.data_ptr<int32_t>() + bi * (n_tiles + 1), tile_ids.data_ptr<int32_t>() + base[bi],
                           n_tiles);
      const int64_t hw = height * width;
      with_channels(K, [&](auto kc) {
        backward_camera<scalar_t, decltype(kc)::value>(
            means2d.data_ptr<scalar_t>() + bi * N * 2, conics.data_ptr<scalar_t>() + bi * N * 3,
            opac.data_ptr<scalar_t>() + bi * N, feats.data_ptr<scalar_t>() + bi * N * K, lists,
            pairs.data_ptr<scalar_t>(), entry_off.data_ptr<int64_t>() + base[bi] + bi, K, width, height, tile_size,
            tiles_x, cst, t_final.data_ptr<scalar_t>() + bi * hw, grad_out.data_ptr<scalar_t>() + bi * hw * K,
            grad_t.data_ptr<scalar_t>() + bi * hw, g_means2d.data_ptr<scalar_t>() + bi * N * 2,
            g_conics.data_ptr<scalar_t>() + bi * N * 3, g_opac.data_ptr<scalar_t>() + bi * N,
            g_feats.data_ptr<scalar_t>() + bi * N * K, n_threads);
      });
    }
  });
  return {g_means2d, g_conics, g_opac, g_feats};
}

// Diagnostics for the benchmark: (tile pairs, pixel-Gaussian pairs with alpha >= alpha_min, pairs that
// contribute after the T_MIN early stop), summed over cameras.
std::vector<int64_t> count_pairs(torch::Tensor means2d, torch::Tensor conics, torch::Tensor opac,
                                 torch::Tensor feats, torch::Tensor radii, torch::Tensor depths, int64_t width,
                                 int64_t height, int64_t tile_size, double alpha_min, double alpha_max,
                                 double t_min) {
  check_inputs(means2d, conics, opac, feats, radii, depths);
  const auto B = means2d.size(0), N = means2d.size(1);
  const int tiles_x = (width + tile_size - 1) / tile_size, tiles_y = (height + tile_size - 1) / tile_size;
  int64_t tile_pairs = 0, overlap = 0, contrib = 0;
  AT_DISPATCH_FLOATING_TYPES(feats.scalar_type(), "count_pairs", [&] {
    for (int64_t bi = 0; bi < B; ++bi) {
      const scalar_t* m = means2d.data_ptr<scalar_t>() + bi * N * 2;
      const scalar_t* q = conics.data_ptr<scalar_t>() + bi * N * 3;
      const scalar_t* o = opac.data_ptr<scalar_t>() + bi * N;
      const int32_t* r = radii.data_ptr<int32_t>() + bi * N * 2;
      const auto lists = bin_gaussians(m, r, depths.data_ptr<scalar_t>() + bi * N, N, tiles_x, tiles_y, tile_size);
      tile_pairs += static_cast<int64_t>(lists.ids.size()) * tile_size * tile_size;
      std::vector<double> T(width * height, 1.0);
      for (int tile = 0; tile + 1 < static_cast<int>(lists.offsets.size()); ++tile) {
        const int tx0 = (tile % tiles_x) * tile_size, ty0 = (tile / tiles_x) * tile_size;
        const int tx1 = std::min<int>(tx0 + tile_size, width), ty1 = std::min<int>(ty0 + tile_size, height);
        for (int e = lists.offsets[tile]; e < lists.offsets[tile + 1]; ++e) {
          const int32_t g = lists.ids[e];
          const Span s = pixel_span(m[2 * g], m[2 * g + 1], r[2 * g], r[2 * g + 1], tx0, ty0, tx1, ty1);
          for (int y = s.y0; y < s.y1; ++y)
            for (int x = s.x0; x < s.x1; ++x) {
              const double dx = m[2 * g] - (x + 0.5), dy = m[2 * g + 1] - (y + 0.5);
              const double sigma = 0.5 * (q[3 * g] * dx * dx + q[3 * g + 2] * dy * dy) + q[3 * g + 1] * dx * dy;
              const double alpha = std::min(alpha_max, o[g] * std::exp(-sigma));
              if (sigma < 0 || alpha < alpha_min) continue;
              ++overlap;
              double& t = T[y * width + x];
              if (t * (1 - alpha) > t_min) {
                ++contrib;
                t *= 1 - alpha;
              } else {
                t = 0;  // done: nothing behind counts
              }
            }
        }
      }
    }
  });
  return {tile_pairs, overlap, contrib};
}

// ---------------------------------------------------------------------------------------------------
// EWA projection, fused (same math as mgpp/render/projection.py, which the tests hold it to), with its
// hand-written backward. One Gaussian per loop iteration, all cameras inside: no shared writes.

template <typename T>
struct Mat3 {
  T m[3][3];
};

template <typename T>
inline Mat3<T> quat_rotmat(T w, T x, T y, T z) {
  return {{{1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)},
           {2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)},
           {2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)}}};
}

// Camera-space mean p, camera covariance, and the pieces backward needs, for one (camera, Gaussian).
template <typename T>
struct ProjState {
  T p[3];          // camera-space mean
  T cov_c[3][3];   // camera-space covariance
  T J[2][3];       // perspective Jacobian at the frustum-clamped mean
  T dtx_dx, dtx_dz, dty_dy, dty_dz;  // how the clamped tx, ty depend on x, y, z
  T A, B, C;       // dilated 2D covariance entries (A = xx, B = xy, C = yy)
  T det;
};

template <typename T>
inline void project_one(const T* mean, const Mat3<T>& cov, const T* vm, const T* K, int width, int height,
                        double slack, double eps2d, ProjState<T>& st) {
  for (int r = 0; r < 3; ++r) st.p[r] = vm[4 * r] * mean[0] + vm[4 * r + 1] * mean[1] + vm[4 * r + 2] * mean[2] + vm[4 * r + 3];
  T wc[3][3];  // W * cov
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) wc[r][c] = vm[4 * r] * cov.m[0][c] + vm[4 * r + 1] * cov.m[1][c] + vm[4 * r + 2] * cov.m[2][c];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) st.cov_c[r][c] = wc[r][0] * vm[4 * c] + wc[r][1] * vm[4 * c + 1] + wc[r][2] * vm[4 * c + 2];
  const T fx = K[0], fy = K[4], cx = K[2], cy = K[5];
  const T z = st.p[2];
  const T tan_x = T(0.5) * width / fx, tan_y = T(0.5) * height / fy;
  const T lim_x_hi = (width - cx) / fx + T(slack) * tan_x, lim_x_lo = cx / fx + T(slack) * tan_x;
  const T lim_y_hi = (height - cy) / fy + T(slack) * tan_y, lim_y_lo = cy / fy + T(slack) * tan_y;
  const T rx = st.p[0] / z, ry = st.p[1] / z;
  T tx, ty;
  if (rx < -lim_x_lo) tx = -lim_x_lo * z, st.dtx_dx = 0, st.dtx_dz = -lim_x_lo;
  else if (rx > lim_x_hi) tx = lim_x_hi * z, st.dtx_dx = 0, st.dtx_dz = lim_x_hi;
  else tx = st.p[0], st.dtx_dx = 1, st.dtx_dz = 0;
  if (ry < -lim_y_lo) ty = -lim_y_lo * z, st.dty_dy = 0, st.dty_dz = -lim_y_lo;
  else if (ry > lim_y_hi) ty = lim_y_hi * z, st.dty_dy = 0, st.dty_dz = lim_y_hi;
  else ty = st.p[1], st.dty_dy = 1, st.dty_dz = 0;
  st.J[0][0] = fx / z, st.J[0][1] = 0, st.J[0][2] = -fx * tx / (z * z);
  st.J[1][0] = 0, st.J[1][1] = fy / z, st.J[1][2] = -fy * ty / (z * z);
  T jc[2][3];
  for (int r = 0; r < 2; ++r)
    for (int c = 0; c < 3; ++c) jc[r][c] = st.J[r][0] * st.cov_c[0][c] + st.J[r][1] * st.cov_c[1][c] + st.J[r][2] * st.cov_c[2][c];
  const T c00 = jc[0][0] * st.J[0][0] + jc[0][1] * st.J[0][1] + jc[0][2] * st.J[0][2];
  const T c01 = jc[0][0] * st.J[1][0] + jc[0][1] * st.J[1][1] + jc[0][2] * st.J[1][2];
  const T c11 = jc[1][0] * st.J[1][0] + jc[1][1] * st.J[1][1] + jc[1][2] * st.J[1][2];
  st.A = c00 + T(eps2d), st.B = c01, st.C = c11 + T(eps2d);
  st.det = st.A * st.C - st.B * st.B;
}

template <typename T>
inline Mat3<T> world_cov(const T* q, const T* s, Mat3<T>& R, T& qn) {
  qn = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  R = quat_rotmat(q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn);
  Mat3<T> cov;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c)
      cov.m[r][c] = R.m[r][0] * R.m[c][0] * s[0] * s[0] + R.m[r][1] * R.m[c][1] * s[1] * s[1] + R.m[r][2] * R.m[c][2] * s[2] * s[2];
  return cov;
}

// Returns (means2d [B,N,2], conics [B,N,3], depths [B,N], radii [B,N,2] int32).
std::vector<torch::Tensor> project_forward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                           torch::Tensor opac, torch::Tensor viewmats, torch::Tensor Ks, int64_t width,
                                           int64_t height, double near_plane, double eps2d, double alpha_min,
                                           double extent_max, double frustum_slack, double radius_max,
                                           int64_t n_threads) {
  for (const auto* t : {&means, &quats, &scales, &opac, &viewmats, &Ks})
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous() && t->scalar_type() == means.scalar_type(),
                "project_cpu: tensors must be contiguous CPU tensors of one dtype");
  const auto N = means.size(0), B = viewmats.size(0);
  auto means2d = torch::zeros({B, N, 2}, means.options());
  auto conics = torch::zeros({B, N, 3}, means.options());
  auto depths = torch::zeros({B, N}, means.options());
  auto radii = torch::zeros({B, N, 2}, torch::dtype(torch::kInt32));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    using T = scalar_t;
    const T *mp = means.data_ptr<T>(), *qp = quats.data_ptr<T>(), *sp = scales.data_ptr<T>(), *op = opac.data_ptr<T>();
    const T *vp = viewmats.data_ptr<T>(), *kp = Ks.data_ptr<T>();
    T *m2 = means2d.data_ptr<T>(), *cn = conics.data_ptr<T>(), *dp = depths.data_ptr<T>();
    int32_t* rp = radii.data_ptr<int32_t>();
    _Pragma("omp parallel for schedule(static) num_threads(n_threads)")  // _Pragma: inside a macro argument
    for (int64_t g = 0; g < N; ++g) {
      Mat3<T> R;
      T qn;
      const Mat3<T> cov = world_cov(qp + 4 * g, sp + 3 * g, R, qn);
      const double ratio = std::max(static_cast<double>(op[g]) / alpha_min, 1.0);
      const double extent = std::min(std::sqrt(2.0 * std::log(ratio)), extent_max);
      for (int64_t b = 0; b < B; ++b) {
        ProjState<T> st;
        const T* K = kp + 9 * b;
        project_one(mp + 3 * g, cov, vp + 16 * b, K, width, height, frustum_slack, eps2d, st);
        const int64_t o = b * N + g;
        const T z = st.p[2];
        dp[o] = z;
        const bool in_front = z > near_plane;
        const T zs = in_front ? z : T(1);
        m2[2 * o] = K[0] * st.p[0] / zs + K[2];
        m2[2 * o + 1] = K[4] * st.p[1] / zs + K[5];
        if (!in_front) continue;  // conics stay 0, radii 0: culled
        const T det = std::max(st.det, T(1e-10));
        cn[3 * o] = st.C / det, cn[3 * o + 1] = -st.B / det, cn[3 * o + 2] = st.A / det;
        if (!(st.det > 0) || op[g] < alpha_min) continue;
        const double rx = std::min(std::ceil(extent * std::sqrt(static_cast<double>(st.A))), radius_max);
        const double ry = std::min(std::ceil(extent * std::sqrt(static_cast<double>(st.C))), radius_max);
        const double u = m2[2 * o], v = m2[2 * o + 1];
        if (!(rx > 0 && ry > 0 && u + rx > 0 && u - rx < width && v + ry > 0 && v - ry < height)) continue;
        rp[2 * o] = static_cast<int32_t>(rx), rp[2 * o + 1] = static_cast<int32_t>(ry);
      }
    }
  });
  return {means2d, conics, depths, radii};
}

// Gradients (means [N,3], quats [N,4], scales [N,3]) from those of (means2d, conics, depths).
std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor viewmats, torch::Tensor Ks, torch::Tensor radii,
                                            torch::Tensor g_means2d, torch::Tensor g_conics, torch::Tensor g_depths,
                                            int64_t width, int64_t height, double near_plane, double eps2d,
                                            double frustum_slack, int64_t n_threads) {
  const auto N = means.size(0), B = viewmats.size(0);
  for (const auto* t : {&g_means2d, &g_conics, &g_depths, &radii})
    TORCH_CHECK(t->is_contiguous(), "project_cpu: gradients must be contiguous");
  auto g_means = torch::zeros_like(means), g_quats = torch::zeros_like(quats), g_scales = torch::zeros_like(scales);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
    using T = scalar_t;
    const T *mp = means.data_ptr<T>(), *qp = quats.data_ptr<T>(), *sp = scales.data_ptr<T>();
    const T *vp = viewmats.data_ptr<T>(), *kp = Ks.data_ptr<T>();
    const T *gm2 = g_means2d.data_ptr<T>(), *gcn = g_conics.data_ptr<T>(), *gdp = g_depths.data_ptr<T>();
    const int32_t* rp = radii.data_ptr<int32_t>();
    T *gm = g_means.data_ptr<T>(), *gq = g_quats.data_ptr<T>(), *gs = g_scales.data_ptr<T>();
    _Pragma("omp parallel for schedule(static) num_threads(n_threads)")  // _Pragma: inside a macro argument
    for (int64_t g = 0; g < N; ++g) {
      Mat3<T> R;
      T qn;
      const T* s = sp + 3 * g;
      const Mat3<T> cov = world_cov(qp + 4 * g, s, R, qn);
      T g_cov[3][3] = {{0}};  // dL/d(world covariance)
      T g_mean[3] = {0, 0, 0};
      for (int64_t b = 0; b < B; ++b) {
        const int64_t o = b * N + g;
        const T* vm = vp + 16 * b;
        const T* K = kp + 9 * b;
        ProjState<T> st;
        project_one(mp + 3 * g, cov, vm, K, width, height, frustum_slack, eps2d, st);
        const T z = st.p[2];
        const bool in_front = z > near_plane;
        T g_p[3] = {0, 0, 0};
        g_p[2] += gdp[o];  // depth = z (also when culled, as in the PyTorch version)
        if (!in_front) {
          // means2d used z = 1 there: only x, y carry gradient, through f * x + c
          g_p[0] += gm2[2 * o] * K[0], g_p[1] += gm2[2 * o + 1] * K[4];
        } else {
          const T fx = K[0], fy = K[4];
          g_p[0] += gm2[2 * o] * fx / z;
          g_p[1] += gm2[2 * o + 1] * fy / z;
          g_p[2] -= (gm2[2 * o] * fx * st.p[0] + gm2[2 * o + 1] * fy * st.p[1]) / (z * z);
          // conic = (C, -B, A) / det, with det clamped at 1e-10 as in forward
          const T det = std::max(st.det, T(1e-10));
          const T ga = gcn[3 * o], gb = gcn[3 * o + 1], gc = gcn[3 * o + 2];
          T gA = gc / det, gB = -gb / det, gC = ga / det;
          if (st.det > T(1e-10)) {
            const T g_det = -(ga * st.C - gb * st.B + gc * st.A) / (det * det);
            gA += g_det * st.C, gC += g_det * st.A, gB += -2 * g_det * st.B;
          }
          // cov2d = J cov_c J^T: dL/dcov2d as a symmetric matrix G (B appears as 0.5 (c01 + c10))
          const T G[2][2] = {{gA, T(0.5) * gB}, {T(0.5) * gB, gC}};
          // dL/dcov_c = J^T G J
          T gcc[3][3];
          for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
              gcc[r][c] = st.J[0][r] * (G[0][0] * st.J[0][c] + G[0][1] * st.J[1][c]) +
                          st.J[1][r] * (G[1][0] * st.J[0][c] + G[1][1] * st.J[1][c]);
          // dL/dJ = 2 G J cov_c
          T gJ[2][3];
          for (int r = 0; r < 2; ++r)
            for (int c = 0; c < 3; ++c) {
              T acc = 0;
              for (int k = 0; k < 3; ++k) acc += (G[r][0] * st.J[0][k] + G[r][1] * st.J[1][k]) * st.cov_c[k][c];
              gJ[r][c] = 2 * acc;
            }
          const T tx = -st.J[0][2] * z * z / fx, ty = -st.J[1][2] * z * z / fy;
          const T z2 = z * z, z3 = z2 * z;
          g_p[2] += -gJ[0][0] * fx / z2 - gJ[1][1] * fy / z2;
          // J02 = -fx tx / z^2, tx = tx(x, z); J12 likewise
          g_p[0] += gJ[0][2] * (-fx * st.dtx_dx / z2);
          g_p[2] += gJ[0][2] * (-fx * st.dtx_dz / z2 + 2 * fx * tx / z3);
          g_p[1] += gJ[1][2] * (-fy * st.dty_dy / z2);
          g_p[2] += gJ[1][2] * (-fy * st.dty_dz / z2 + 2 * fy * ty / z3);
          // cov_c = W cov W^T -> dL/dcov += W^T gcc W
          for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) {
              T acc = 0;
              for (int i = 0; i < 3; ++i)
                for (int j = 0; j < 3; ++j) acc += vm[4 * i + r] * gcc[i][j] * vm[4 * j + c];
              g_cov[r][c] += acc;
            }
        }
        // p = W mean + t
        for (int c = 0; c < 3; ++c) g_mean[c] += vm[c] * g_p[0] + vm[4 + c] * g_p[1] + vm[8 + c] * g_p[2];
      }
      for (int c = 0; c < 3; ++c) gm[3 * g + c] = g_mean[c];
      // cov = M M^T, M = R diag(s): dL/dM = (g_cov + g_cov^T) M
      T gM[3][3];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
          T acc = 0;
          for (int k = 0; k < 3; ++k) acc += (g_cov[r][k] + g_cov[k][r]) * R.m[k][c] * s[c];
          gM[r][c] = acc;
        }
      T gR[3][3];
      for (int c = 0; c < 3; ++c) {
        T acc = 0;
        for (int r = 0; r < 3; ++r) acc += gM[r][c] * R.m[r][c], gR[r][c] = gM[r][c] * s[c];
        gs[3 * g + c] = acc;
      }
      // R(qhat), qhat = q / |q|
      const T w = qp[4 * g] / qn, x = qp[4 * g + 1] / qn, y = qp[4 * g + 2] / qn, zq = qp[4 * g + 3] / qn;
      const T gw = 2 * (-zq * gR[0][1] + y * gR[0][2] + zq * gR[1][0] - x * gR[1][2] - y * gR[2][0] + x * gR[2][1]);
      const T gx = 2 * (y * gR[0][1] + zq * gR[0][2] + y * gR[1][0] - 2 * x * gR[1][1] - w * gR[1][2] + zq * gR[2][0] +
                        w * gR[2][1] - 2 * x * gR[2][2]);
      const T gy = 2 * (-2 * y * gR[0][0] + x * gR[0][1] + w * gR[0][2] + x * gR[1][0] + zq * gR[1][2] - w * gR[2][0] +
                        zq * gR[2][1] - 2 * y * gR[2][2]);
      const T gz = 2 * (-2 * zq * gR[0][0] - w * gR[0][1] + x * gR[0][2] + w * gR[1][0] - 2 * zq * gR[1][1] + y * gR[1][2] +
                        x * gR[2][0] + y * gR[2][1]);
      const T dot = w * gw + x * gx + y * gy + zq * gz;
      gq[4 * g] = (gw - w * dot) / qn, gq[4 * g + 1] = (gx - x * dot) / qn;
      gq[4 * g + 2] = (gy - y * dot) / qn, gq[4 * g + 3] = (gz - zq * dot) / qn;
    }
  });
  return {g_means, g_quats, g_scales};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("rasterize_forward", &rasterize_forward, "Gaussian rasterization forward (CPU)");
  m.def("rasterize_backward", &rasterize_backward, "Gaussian rasterization backward (CPU)");
  m.def("project_forward", &project_forward, "EWA projection forward (CPU)");
  m.def("project_backward", &project_backward, "EWA projection backward (CPU)");
  m.def("count_pairs", &count_pairs, "pixel-Gaussian pair counts (diagnostics)");
}
