// Multi-resolution hash grid (instant-ngp) on the CPU: forward, backward to the table and to
// the positions. Same conventions and arithmetic as HashGridEncoding's torch path in
// nerf/encodings.py, which is the reference (tests compare the two to 1e-6 / 1e-12):
//   x (N,3) float32|float64 in [0,1] (clamped; NaN reads as 0 so a bad point cannot index
//   outside the table), table (T,F) one shared table, level l at rows offsets[l]..,
//   resolution res[l], dense[l] -> row i + j (N+1) + k (N+1)^2, else
//   (i * 1) ^ (j * 2654435761) ^ (k * 805459861) in uint32, & (table_size - 1).
//   Corner c = dx + 2 dy + 4 dz, weight (wz * wy) * wx (the torch path's product order).
//   Output (N, L*F) level-major.
// Parallelism (OpenMP, at::get_num_threads() threads; torch ships libgomp.so.1, the same
// soname, so one OpenMP runtime is loaded):
//   forward, and the position gradient alone (frozen table): over chunks of points;
//   table gradient: over levels (levels own disjoint table rows, so no atomics and a
//   deterministic sum), interleaved (static,1) so dense and hashed levels spread over threads;
//   when there are >= 2x more threads than levels, each level is also split over point
//   ranges into private buffers that are then added (still deterministic). When both
//   gradients are wanted the position gradient is fused into that pass (per-thread (n,3)
//   partials added in thread order), so each cell is located once per backward.
// Every pass prefetches the rows of the cell PF points ahead (software prefetch): the table
// (~50 MB for nerfacto) does not fit L2, and the random reads are then overlapped.
// No -march=native / AVX-512 paths: the gathers are latency-bound, not arithmetic-bound.
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

struct Levels {
  std::vector<int64_t> offsets, res;
  std::vector<uint8_t> dense;
  uint32_t mask;
  int64_t num() const { return static_cast<int64_t>(res.size()); }
};

template <typename scalar_t>
struct Cell {
  int64_t row[8];     // absolute table rows of the 8 corners
  scalar_t w[8];      // trilinear weights
  scalar_t f[3];      // fractional position in the cell
  scalar_t wa[3][2];  // per-axis weights (1 - f, f)
};

template <typename scalar_t>
inline void locate(const scalar_t* p, const Levels& lv, int64_t l, Cell<scalar_t>& c) {
  const int64_t n = lv.res[l];
  int64_t b[3];
  for (int a = 0; a < 3; ++a) {
    scalar_t v = p[a];
    v = v > scalar_t(0) ? (v < scalar_t(1) ? v : scalar_t(1)) : scalar_t(0);  // NaN -> 0
    const scalar_t s = v * static_cast<scalar_t>(n);
    int64_t bi = static_cast<int64_t>(std::floor(s));
    if (bi > n - 1) bi = n - 1;  // x = 1 uses the last cell with frac 1
    b[a] = bi;
    c.f[a] = s - static_cast<scalar_t>(bi);
    c.wa[a][0] = scalar_t(1) - c.f[a];
    c.wa[a][1] = c.f[a];
  }
  const int64_t off = lv.offsets[l];
  if (lv.dense[l]) {
    const int64_t s1 = n + 1, s2 = s1 * s1;
    for (int k = 0; k < 8; ++k)
      c.row[k] = off + (b[0] + (k & 1)) + (b[1] + (k >> 1 & 1)) * s1 + (b[2] + (k >> 2 & 1)) * s2;
  } else {
    for (int k = 0; k < 8; ++k) {
      const uint32_t h = static_cast<uint32_t>(b[0] + (k & 1)) ^
                         (static_cast<uint32_t>(b[1] + (k >> 1 & 1)) * 2654435761u) ^
                         (static_cast<uint32_t>(b[2] + (k >> 2 & 1)) * 805459861u);
      c.row[k] = off + static_cast<int64_t>(h & lv.mask);
    }
  }
  for (int k = 0; k < 8; ++k)
    c.w[k] = (c.wa[2][k >> 2 & 1] * c.wa[1][k >> 1 & 1]) * c.wa[0][k & 1];
}

// Visit points [p0, p1) of level l in order, locating each cell PF points ahead and
// prefetching its 8 rows of mem (read or write), so random table accesses overlap.
constexpr int PF = 8;
// Points per task of the point-parallel passes; a task sweeps them level by level, so one
// level's rows are touched together (measured ~2.7x faster forward than point-by-point).
constexpr int64_t CHUNK = 512;

template <typename scalar_t, bool WRITE, typename Body>
inline void for_cells(const scalar_t* x, const Levels& lv, int64_t l, int64_t p0, int64_t p1,
                      const scalar_t* mem, int64_t F, Body body, const scalar_t* also = nullptr) {
  Cell<scalar_t> ring[PF];
  auto fetch = [&](int64_t i) {
    Cell<scalar_t>& c = ring[i % PF];
    locate(x + 3 * i, lv, l, c);
    for (int k = 0; k < 8; ++k) __builtin_prefetch(mem + c.row[k] * F, WRITE ? 1 : 0, 3);
    if (also != nullptr)  // the fused backward also reads the table rows
      for (int k = 0; k < 8; ++k) __builtin_prefetch(also + c.row[k] * F, 0, 3);
  };
  for (int64_t i = p0; i < std::min(p1, p0 + PF); ++i) fetch(i);
  for (int64_t i = p0; i < p1; ++i) {
    body(i, ring[i % PF]);
    if (i + PF < p1) fetch(i + PF);
  }
}

// FC > 0: feature count known at compile time (unrolled); FC == 0: runtime F.
template <typename scalar_t, int FC>
void forward_impl(const scalar_t* x, const scalar_t* table, scalar_t* out, int64_t n_pts,
                  int64_t F_rt, const Levels& lv) {
  const int64_t F = FC > 0 ? FC : F_rt;
  const int64_t L = lv.num();
  const int64_t chunks = (n_pts + CHUNK - 1) / CHUNK;
#pragma omp parallel for schedule(static) num_threads(at::get_num_threads())
  for (int64_t ch = 0; ch < chunks; ++ch) {
    const int64_t p0 = ch * CHUNK, p1 = std::min(n_pts, p0 + CHUNK);
    for (int64_t l = 0; l < L; ++l) {
      for_cells<scalar_t, false>(x, lv, l, p0, p1, table, F, [&](int64_t i, const Cell<scalar_t>& c) {
        scalar_t acc[FC > 0 ? FC : 1] = {};
        scalar_t* o = out + (i * L + l) * F;
        if (FC > 0) {
          for (int k = 0; k < 8; ++k) {
            const scalar_t* t = table + c.row[k] * F;
            for (int f = 0; f < FC; ++f) acc[f] += c.w[k] * t[f];
          }
          for (int f = 0; f < FC; ++f) o[f] = acc[f];
        } else {
          for (int64_t f = 0; f < F; ++f) o[f] = scalar_t(0);
          for (int k = 0; k < 8; ++k) {
            const scalar_t* t = table + c.row[k] * F;
            for (int64_t f = 0; f < F; ++f) o[f] += c.w[k] * t[f];
          }
        }
      });
    }
  }
}

// d out / d x_a for one point and level, dotted with the incoming gradient g (F,).
template <typename scalar_t, int FC>
inline void point_grad(const Cell<scalar_t>& c, const scalar_t* table, const scalar_t* g,
                       int64_t F, scalar_t res, scalar_t gx[3]) {
  scalar_t dot[8];
  for (int k = 0; k < 8; ++k) {
    const scalar_t* t = table + c.row[k] * F;
    scalar_t s = 0;
    for (int64_t f = 0; f < (FC > 0 ? FC : F); ++f) s += t[f] * g[f];
    dot[k] = s;
  }
  // d/df_x = sum over the (y, z) corners of wy wz (dot[x=1] - dot[x=0]); likewise y and z.
  const scalar_t (*w)[2] = c.wa;
  scalar_t sx = 0, sy = 0, sz = 0;
  for (int j = 0; j < 2; ++j)
    for (int i = 0; i < 2; ++i) {
      sx += w[1][i] * w[2][j] * (dot[1 + 2 * i + 4 * j] - dot[2 * i + 4 * j]);
      sy += w[0][i] * w[2][j] * (dot[i + 2 + 4 * j] - dot[i + 4 * j]);
      sz += w[0][i] * w[1][j] * (dot[i + 2 * j + 4] - dot[i + 2 * j]);
    }
  gx[0] += sx * res;  // d frac / d x = N_l inside the clamp
  gx[1] += sy * res;
  gx[2] += sz * res;
}

template <typename scalar_t>
inline bool inside(scalar_t v) { return v >= scalar_t(0) && v <= scalar_t(1); }  // clamp grad

template <typename scalar_t, int FC>
void grad_x_impl(const scalar_t* gout, const scalar_t* x, const scalar_t* table, scalar_t* gx,
                 int64_t n_pts, int64_t F_rt, const Levels& lv) {
  const int64_t F = FC > 0 ? FC : F_rt;
  const int64_t L = lv.num();
  const int64_t chunks = (n_pts + CHUNK - 1) / CHUNK;
#pragma omp parallel for schedule(static) num_threads(at::get_num_threads())
  for (int64_t ch = 0; ch < chunks; ++ch) {
    const int64_t p0 = ch * CHUNK, p1 = std::min(n_pts, p0 + CHUNK);
    scalar_t acc[CHUNK][3] = {};  // levels summed in order 0..L-1 per point
    for (int64_t l = 0; l < L; ++l) {
      const scalar_t res = static_cast<scalar_t>(lv.res[l]);
      for_cells<scalar_t, false>(x, lv, l, p0, p1, table, F, [&](int64_t i, const Cell<scalar_t>& c) {
        point_grad<scalar_t, FC>(c, table, gout + (i * L + l) * F, F, res, acc[i - p0]);
      });
    }
    for (int64_t i = p0; i < p1; ++i)
      for (int a = 0; a < 3; ++a) gx[3 * i + a] = inside(x[3 * i + a]) ? acc[i - p0][a] : scalar_t(0);
  }
}

template <typename scalar_t>
void sum_gx(const std::vector<scalar_t>& bufs, const scalar_t* x, scalar_t* gx, int64_t n_pts, int threads) {
  if (gx == nullptr) return;
#pragma omp parallel for schedule(static) num_threads(threads)
  for (int64_t e = 0; e < n_pts * 3; ++e) {
    scalar_t s = 0;
    for (int t = 0; t < threads; ++t) s += bufs[t * n_pts * 3 + e];
    gx[e] = inside(x[e]) ? s : scalar_t(0);
  }
}

// Scatter one level's contributions of points [p0, p1) into dst, whose row 0 is table row base.
// With gxbuf (n, 3) (this thread's), the position gradient of the level is added there too,
// reusing the located cell (fused backward: one pass over the cells instead of two).
template <typename scalar_t, int FC>
void scatter_level(const scalar_t* gout, const scalar_t* x, scalar_t* dst, int64_t base,
                   int64_t p0, int64_t p1, int64_t F, const Levels& lv, int64_t l,
                   const scalar_t* table, scalar_t* gxbuf) {
  const int64_t L = lv.num();
  const scalar_t res = static_cast<scalar_t>(lv.res[l]);
  for_cells<scalar_t, true>(x, lv, l, p0, p1, dst - base * F, F, [&](int64_t i, const Cell<scalar_t>& c) {
    const scalar_t* g = gout + (i * L + l) * F;
    if (gxbuf != nullptr) point_grad<scalar_t, FC>(c, table, g, F, res, gxbuf + 3 * i);
    for (int k = 0; k < 8; ++k) {
      scalar_t* t = dst + (c.row[k] - base) * F;
      for (int64_t f = 0; f < (FC > 0 ? FC : F); ++f) t[f] += c.w[k] * g[f];
    }
  }, gxbuf != nullptr ? table : nullptr);
}

template <typename scalar_t, int FC>
void grad_table_impl(const scalar_t* gout, const scalar_t* x, scalar_t* gt, int64_t n_pts,
                     int64_t F_rt, const Levels& lv, const std::vector<int64_t>& sizes,
                     const scalar_t* table, scalar_t* gx) {
  const int64_t F = FC > 0 ? FC : F_rt;
  const int64_t L = lv.num();
  const int threads = at::get_num_threads();
  const int64_t parts = std::max<int64_t>(1, std::min<int64_t>(threads / L, n_pts / 4096));
  // gx != nullptr: per-thread (n, 3) partial position gradients, added in thread order below
  std::vector<scalar_t> gxbufs(gx != nullptr ? static_cast<size_t>(threads * n_pts * 3) : 0, scalar_t(0));
  auto buf = [&]() { return gx != nullptr ? gxbufs.data() + omp_get_thread_num() * n_pts * 3 : nullptr; };
  if (parts == 1) {
#pragma omp parallel for schedule(static, 1) num_threads(threads)
    for (int64_t l = 0; l < L; ++l)
      scatter_level<scalar_t, FC>(gout, x, gt + lv.offsets[l] * F, lv.offsets[l], 0, n_pts, F, lv, l,
                                  table, buf());
    sum_gx(gxbufs, x, gx, n_pts, threads);
    return;
  }
  // Part 0 of each level writes the output, parts 1.. write private slices, added afterwards.
  std::vector<int64_t> scratch_off(L * parts, 0);
  int64_t total = 0;
  for (int64_t l = 0; l < L; ++l)
    for (int64_t p = 1; p < parts; ++p) { scratch_off[l * parts + p] = total; total += sizes[l] * F; }
  std::vector<scalar_t> scratch(static_cast<size_t>(total), scalar_t(0));
#pragma omp parallel for schedule(static, 1) num_threads(threads)
  for (int64_t task = 0; task < L * parts; ++task) {
    const int64_t l = task % L, p = task / L;
    const int64_t p0 = n_pts * p / parts, p1 = n_pts * (p + 1) / parts;
    scalar_t* dst = p == 0 ? gt + lv.offsets[l] * F : scratch.data() + scratch_off[l * parts + p];
    scatter_level<scalar_t, FC>(gout, x, dst, lv.offsets[l], p0, p1, F, lv, l, table, buf());
  }
  sum_gx(gxbufs, x, gx, n_pts, threads);
  for (int64_t l = 0; l < L; ++l) {
    scalar_t* dst = gt + lv.offsets[l] * F;
    const int64_t m = sizes[l] * F;
    for (int64_t p = 1; p < parts; ++p) {
      const scalar_t* src = scratch.data() + scratch_off[l * parts + p];
#pragma omp parallel for schedule(static) num_threads(threads)
      for (int64_t e = 0; e < m; ++e) dst[e] += src[e];
    }
  }
}

Levels make_levels(const std::vector<int64_t>& offsets, const std::vector<int64_t>& res,
                   const std::vector<bool>& dense, int64_t table_size) {
  TORCH_CHECK(offsets.size() == res.size() && res.size() == dense.size(), "level arrays differ in length");
  TORCH_CHECK(table_size > 0 && (table_size & (table_size - 1)) == 0 && table_size <= (int64_t(1) << 32),
              "hash table size must be a power of two <= 2^32");
  Levels lv{offsets, res, std::vector<uint8_t>(dense.begin(), dense.end()),
            static_cast<uint32_t>(table_size - 1)};
  return lv;
}

void check_inputs(const torch::Tensor& x, const torch::Tensor& table) {
  TORCH_CHECK(x.device().is_cpu() && table.device().is_cpu(), "hashgrid_cpp: CPU tensors only");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "positions must be (n, 3)");
  TORCH_CHECK(table.dim() == 2, "table must be (rows, features)");
  TORCH_CHECK(x.scalar_type() == table.scalar_type(), "positions and table must share a dtype");
  TORCH_CHECK(x.is_contiguous() && table.is_contiguous(), "inputs must be contiguous");
}

#define HG_DISPATCH_F(F, FN, ...)                           \
  switch (F) {                                              \
    case 1: FN<scalar_t, 1>(__VA_ARGS__); break;            \
    case 2: FN<scalar_t, 2>(__VA_ARGS__); break;            \
    case 4: FN<scalar_t, 4>(__VA_ARGS__); break;            \
    case 8: FN<scalar_t, 8>(__VA_ARGS__); break;            \
    default: FN<scalar_t, 0>(__VA_ARGS__); break;           \
  }

torch::Tensor forward(torch::Tensor x, torch::Tensor table, std::vector<int64_t> offsets,
                      std::vector<int64_t> res, std::vector<bool> dense, int64_t table_size) {
  check_inputs(x, table);
  const Levels lv = make_levels(offsets, res, dense, table_size);
  const int64_t n = x.size(0), F = table.size(1);
  auto out = torch::empty({n, lv.num() * F}, table.options());
  if (n == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "hashgrid_forward", [&] {
    HG_DISPATCH_F(F, forward_impl, x.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(),
                  out.data_ptr<scalar_t>(), n, F, lv);
  });
  return out;
}

std::vector<torch::Tensor> backward(torch::Tensor grad_out, torch::Tensor x, torch::Tensor table,
                                    std::vector<int64_t> offsets, std::vector<int64_t> res,
                                    std::vector<bool> dense, int64_t table_size,
                                    std::vector<int64_t> sizes, bool need_x, bool need_table) {
  check_inputs(x, table);
  const Levels lv = make_levels(offsets, res, dense, table_size);
  const int64_t n = x.size(0), F = table.size(1);
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.scalar_type() == x.scalar_type() &&
              grad_out.dim() == 2 && grad_out.size(0) == n && grad_out.size(1) == lv.num() * F,
              "grad_out must be contiguous (n, L*F) in the positions' dtype");
  TORCH_CHECK(static_cast<int64_t>(sizes.size()) == lv.num(), "one size per level");
  torch::Tensor gx, gt;
  if (need_x) gx = torch::zeros_like(x);
  if (need_table) gt = torch::zeros_like(table);
  if (n == 0) return {gx, gt};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "hashgrid_backward", [&] {
    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    scalar_t* gxp = need_x ? gx.data_ptr<scalar_t>() : nullptr;
    if (need_table) {  // fused: the position gradient comes from the same pass
      HG_DISPATCH_F(F, grad_table_impl, g, x.data_ptr<scalar_t>(), gt.data_ptr<scalar_t>(), n, F, lv, sizes,
                    table.data_ptr<scalar_t>(), gxp);
    } else if (need_x) {
      HG_DISPATCH_F(F, grad_x_impl, g, x.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(), gxp, n, F, lv);
    }
  });
  return {gx, gt};
}

}  // namespace

// nerf/csrc/raykernels.cpp (same extension): fused sampler / input-mapping kernels.
torch::Tensor pdf_bins_cpu(torch::Tensor bins, torch::Tensor weights, torch::Tensor u, double padding, double eps);
torch::Tensor render_weights_cpu(torch::Tensor density, torch::Tensor deltas, double tau_max);
std::vector<torch::Tensor> spatial_cpu(torch::Tensor positions, int64_t mode, torch::Tensor aabb);

// The kernels touch no Python object, so they run without the GIL: a GUI main thread (or any
// other Python thread) keeps running while a worker trains or renders. Arguments are converted
// before, and results after, the release (pybind11 call_guard scope).
PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "hash grid forward (N,3) -> (N, L*F)",
        py::call_guard<py::gil_scoped_release>());
  m.def("backward", &backward, "hash grid backward -> [grad_x or None, grad_table or None]",
        py::call_guard<py::gil_scoped_release>());
  m.def("pdf_bins", &pdf_bins_cpu, "PDF resampling of bins (R,S+1) by weights (R,S) at u (R,B) -> (R,B)",
        py::call_guard<py::gil_scoped_release>());
  m.def("render_weights", &render_weights_cpu, "volume rendering weights of density, deltas (R,S)",
        py::call_guard<py::gil_scoped_release>());
  m.def("spatial", &spatial_cpu, "positions (n,3) -> [unit-cube x (n,3) masked, inside (n,)]",
        py::call_guard<py::gil_scoped_release>());
}
