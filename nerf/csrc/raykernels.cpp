// Fused per-ray / per-point kernels of the sampler and the field's input mapping, forward only
// (no autograd): each replaces a chain of 10-30 small torch ops whose fork/join and memory passes
// dominated a cpu-fast render (and stalled badly when another process shares the 2 cores).
// The torch code each one replaces is the reference (tests compare the two):
//   pdf_bins       nerf/samplers.py pdf_bins (after u is drawn): histogram padding, CDF, inverse
//                  CDF by searchsorted(right), interpolation, sort. Cumulative sums accumulate in
//                  double as torch's CPU cumsum does; u (R, B) comes from torch (same RNG stream).
//   render_weights nerf/render.py weights_and_transmittance (weights only).
//   spatial        nerf/fields.py _Spatial.forward: L-inf / L2 contraction + (c + 2) / 4, or the
//                  AABB map; inside = all(0 < x < 1); x * inside (a NaN stays NaN, as torch).
// float32 / float64 CPU tensors, contiguous; parallel over rays (points) with OpenMP.
#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

void check_cpu_float(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu() && t.is_contiguous(), name, " must be a contiguous CPU tensor");
  TORCH_CHECK(t.scalar_type() == torch::kFloat || t.scalar_type() == torch::kDouble, name,
              " must be float32 or float64");
}

template <typename scalar_t>
void pdf_bins_impl(const scalar_t* bins, const scalar_t* weights, const scalar_t* u, scalar_t* out,
                   int64_t R, int64_t S, int64_t B, scalar_t padding, scalar_t eps) {
#pragma omp parallel num_threads(at::get_num_threads())
  {
    std::vector<scalar_t> cdf(S + 1);
    std::vector<scalar_t> w(S);
#pragma omp for schedule(static)
    for (int64_t r = 0; r < R; ++r) {
      const scalar_t* wr = weights + r * S;
      const scalar_t* br = bins + r * (S + 1);
      const scalar_t* ur = u + r * B;
      scalar_t* o = out + r * B;
      double sum = 0.0;
      for (int64_t i = 0; i < S; ++i) {
        w[i] = std::max(wr[i], scalar_t(0)) + padding;
        sum += static_cast<double>(w[i]);
      }
      const scalar_t total = static_cast<scalar_t>(sum);
      const scalar_t pad = std::max(eps - total, scalar_t(0));  // an all-zero ray becomes uniform
      const scalar_t add = pad / static_cast<scalar_t>(S), denom = total + pad;
      double acc = 0.0;
      cdf[0] = 0;
      for (int64_t i = 0; i < S; ++i) {
        acc += static_cast<double>((w[i] + add) / denom);
        cdf[i + 1] = std::min(static_cast<scalar_t>(acc), scalar_t(1));
      }
      int64_t ind = 0;  // u is sorted: walk the CDF once (searchsorted right: first cdf > u)
      for (int64_t j = 0; j < B; ++j) {
        const scalar_t uj = ur[j];
        if (j > 0 && uj < ur[j - 1]) ind = 0;  // unsorted u: restart the walk
        while (ind <= S && !(cdf[ind] > uj)) ++ind;
        const int64_t below = std::min<int64_t>(std::max<int64_t>(ind - 1, 0), S);
        const int64_t above = std::min<int64_t>(ind, S);
        const scalar_t c0 = cdf[below], c1 = cdf[above];
        scalar_t t = (uj - c0) / (c1 - c0);
        if (std::isnan(t)) t = 0;  // nan_to_num then clip to [0, 1]: +inf -> 1, -inf -> 0
        t = std::min(std::max(t, scalar_t(0)), scalar_t(1));
        o[j] = br[below] + t * (br[above] - br[below]);
      }
      for (int64_t j = 1; j < B; ++j) {  // insertion sort: the output is already (nearly) sorted
        const scalar_t v = o[j];
        int64_t k = j - 1;
        while (k >= 0 && o[k] > v) { o[k + 1] = o[k]; --k; }
        o[k + 1] = v;
      }
    }
  }
}

template <typename scalar_t>
void weights_impl(const scalar_t* density, const scalar_t* deltas, scalar_t* out, int64_t R, int64_t S,
                  scalar_t tau_max) {
#pragma omp parallel for schedule(static) num_threads(at::get_num_threads())
  for (int64_t r = 0; r < R; ++r) {
    double acc = 0.0;  // exclusive sum of tau (torch's cumsum accumulates in double on the CPU)
    for (int64_t i = 0; i < S; ++i) {
      const int64_t k = r * S + i;
      const scalar_t tau = std::min(std::max(density[k], scalar_t(0)) * std::max(deltas[k], scalar_t(0)), tau_max);
      const scalar_t trans = std::exp(-static_cast<scalar_t>(acc));
      out[k] = -std::expm1(-tau) * trans;
      acc += static_cast<double>(tau);
    }
  }
}

template <typename scalar_t>
void spatial_impl(const scalar_t* p, scalar_t* x, bool* inside, int64_t n, int mode, const scalar_t* lo,
                  const scalar_t* hi) {
#pragma omp parallel for schedule(static) num_threads(at::get_num_threads())
  for (int64_t i = 0; i < n; ++i) {
    scalar_t v[3] = {p[3 * i], p[3 * i + 1], p[3 * i + 2]};
    if (mode == 2) {
      for (int a = 0; a < 3; ++a) v[a] = (v[a] - lo[a]) / (hi[a] - lo[a]);
    } else {
      scalar_t mag;
      if (mode == 0) {
        mag = std::max(std::max(std::abs(v[0]), std::abs(v[1])), std::abs(v[2]));
        if (std::isnan(v[0]) || std::isnan(v[1]) || std::isnan(v[2])) mag = NAN;  // amax propagates NaN
      } else {
        mag = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      }
      if (!(mag <= scalar_t(1))) {
        const scalar_t safe = std::max(mag, scalar_t(1));
        const scalar_t scale = scalar_t(2) - scalar_t(1) / safe;
        for (int a = 0; a < 3; ++a) v[a] = scale * (v[a] / safe);
      }
      for (int a = 0; a < 3; ++a) v[a] = (v[a] + scalar_t(2)) / scalar_t(4);
    }
    const bool in = v[0] > 0 && v[0] < 1 && v[1] > 0 && v[1] < 1 && v[2] > 0 && v[2] < 1;
    inside[i] = in;
    const scalar_t m = in ? scalar_t(1) : scalar_t(0);
    for (int a = 0; a < 3; ++a) x[3 * i + a] = v[a] * m;
  }
}

}  // namespace

torch::Tensor pdf_bins_cpu(torch::Tensor bins, torch::Tensor weights, torch::Tensor u, double padding,
                           double eps) {
  check_cpu_float(bins, "bins");
  check_cpu_float(weights, "weights");
  check_cpu_float(u, "u");
  TORCH_CHECK(bins.dim() == 2 && weights.dim() == 2 && u.dim() == 2, "bins, weights, u must be 2-D");
  const int64_t R = weights.size(0), S = weights.size(1), B = u.size(1);
  TORCH_CHECK(S >= 1 && bins.size(0) == R && bins.size(1) == S + 1 && u.size(0) == R,
              "bins must be (R, S + 1), weights (R, S), u (R, B)");
  TORCH_CHECK(bins.scalar_type() == weights.scalar_type() && u.scalar_type() == weights.scalar_type(),
              "bins, weights and u must share a dtype");
  auto out = torch::empty({R, B}, bins.options());
  AT_DISPATCH_FLOATING_TYPES(bins.scalar_type(), "pdf_bins", [&] {
    pdf_bins_impl<scalar_t>(bins.data_ptr<scalar_t>(), weights.data_ptr<scalar_t>(), u.data_ptr<scalar_t>(),
                            out.data_ptr<scalar_t>(), R, S, B, static_cast<scalar_t>(padding),
                            static_cast<scalar_t>(eps));
  });
  return out;
}

torch::Tensor render_weights_cpu(torch::Tensor density, torch::Tensor deltas, double tau_max) {
  check_cpu_float(density, "density");
  check_cpu_float(deltas, "deltas");
  TORCH_CHECK(density.sizes() == deltas.sizes() && density.dim() >= 1 && density.size(-1) >= 1,
              "density and deltas must have one shape with >= 1 sample");
  TORCH_CHECK(density.scalar_type() == deltas.scalar_type(), "density and deltas must share a dtype");
  auto out = torch::empty_like(density);
  const int64_t S = density.size(-1), R = density.numel() / S;
  AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "render_weights", [&] {
    weights_impl<scalar_t>(density.data_ptr<scalar_t>(), deltas.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(),
                           R, S, static_cast<scalar_t>(tau_max));
  });
  return out;
}

std::vector<torch::Tensor> spatial_cpu(torch::Tensor positions, int64_t mode, torch::Tensor aabb) {
  check_cpu_float(positions, "positions");
  TORCH_CHECK(positions.dim() == 2 && positions.size(1) == 3, "positions must be (n, 3)");
  TORCH_CHECK(mode >= 0 && mode <= 2, "mode: 0 linf, 1 l2, 2 aabb");
  auto box = aabb.to(positions.scalar_type()).contiguous();
  TORCH_CHECK(box.numel() == 6, "aabb must be (2, 3)");
  auto x = torch::empty_like(positions);
  auto inside = torch::empty({positions.size(0)}, positions.options().dtype(torch::kBool));
  AT_DISPATCH_FLOATING_TYPES(positions.scalar_type(), "spatial", [&] {
    const scalar_t* b = box.data_ptr<scalar_t>();
    spatial_impl<scalar_t>(positions.data_ptr<scalar_t>(), x.data_ptr<scalar_t>(), inside.data_ptr<bool>(),
                           positions.size(0), static_cast<int>(mode), b, b + 3);
  });
  return {x, inside};
}
