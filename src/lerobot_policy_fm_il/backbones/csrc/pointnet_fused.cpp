// Fused PointNet forward for the CPU: for a block of rows (points), every layer's matmul, LayerNorm and
// ReLU run back to back while the block's activations sit in the L2 cache, and the last layer feeds a
// running max (and arg-max) instead of being written out. PyTorch runs the same network op by op over
// whole (rows x channels) tensors, which makes LayerNorm, ReLU and the max-pool memory-bound.
//
// Registered as torch.ops.fm_il.pointnet_max_forward (see policies/backbones/fused.py, which builds it
// with torch.utils.cpp_extension on first use and falls back to the PyTorch path if that fails).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <ATen/native/CPUBlas.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif
#include <limits>
#include <tuple>
#include <vector>

namespace {

// LayerNorm over each row (two passes over the row, which is in L1: same formula as torch) + ReLU.
// `centered`: the weights were centred over their output channels (W - W.mean(-1)), so every row of
// x @ W already has zero mean and the mean pass is skipped; LayerNorm's output is unchanged.
// `src` rows are `ld` apart (the bf16 path pads rows to whole 16-column panels); `dst` rows are dense.
// AVX-512 where the compiler targets it (-march=native on the machines fm-il runs on): the compiler's
// own vectorisation of these short rows ran 2-3x slower (one accumulator chain, scalar remainders).
#if defined(__AVX512F__)
inline __mmask16 tail_mask(int64_t n) { return static_cast<__mmask16>((1u << n) - 1u); }

template <typename out_t>
void ln_relu_rows(const float* src, int64_t ld, out_t* dst, int64_t rows, int64_t k, const float* __restrict g,
                  const float* __restrict b, float eps, bool centered) {
  const int64_t kv = k / 16 * 16;
  const __mmask16 mt = tail_mask(k - kv);
  for (int64_t r = 0; r < rows; ++r) {
    const float* row = src + r * ld;
    __m512 s0 = _mm512_setzero_ps(), s1 = _mm512_setzero_ps();
    int64_t c = 0;
    float mean = 0.f;
    if (!centered) {
      for (; c + 32 <= kv; c += 32) {
        s0 = _mm512_add_ps(s0, _mm512_loadu_ps(row + c));
        s1 = _mm512_add_ps(s1, _mm512_loadu_ps(row + c + 16));
      }
      if (c < kv) s0 = _mm512_add_ps(s0, _mm512_loadu_ps(row + c));
      if (mt) s1 = _mm512_add_ps(s1, _mm512_maskz_loadu_ps(mt, row + kv));
      mean = _mm512_reduce_add_ps(_mm512_add_ps(s0, s1)) / k;
    }
    const __m512 vm = _mm512_set1_ps(mean);
    s0 = _mm512_setzero_ps();
    s1 = _mm512_setzero_ps();
    for (c = 0; c + 32 <= kv; c += 32) {
      const __m512 d0 = _mm512_sub_ps(_mm512_loadu_ps(row + c), vm);
      const __m512 d1 = _mm512_sub_ps(_mm512_loadu_ps(row + c + 16), vm);
      s0 = _mm512_fmadd_ps(d0, d0, s0);
      s1 = _mm512_fmadd_ps(d1, d1, s1);
    }
    if (c < kv) {
      const __m512 d = _mm512_sub_ps(_mm512_loadu_ps(row + c), vm);
      s0 = _mm512_fmadd_ps(d, d, s0);
    }
    if (mt) {
      const __m512 d = _mm512_maskz_sub_ps(mt, _mm512_maskz_loadu_ps(mt, row + kv), vm);
      s1 = _mm512_fmadd_ps(d, d, s1);
    }
    const float rstd = 1.0f / std::sqrt(_mm512_reduce_add_ps(_mm512_add_ps(s0, s1)) / k + eps);
    const __m512 vr = _mm512_set1_ps(rstd), zero = _mm512_setzero_ps();
    out_t* out = dst + r * k;
    for (c = 0; c < k; c += 16) {
      const __mmask16 m = c + 16 <= k ? static_cast<__mmask16>(0xFFFF) : mt;
      const __m512 x = _mm512_maskz_loadu_ps(m, row + c);
      __m512 y = _mm512_mul_ps(_mm512_sub_ps(x, vm), vr);
      y = _mm512_fmadd_ps(y, _mm512_maskz_loadu_ps(m, g + c), _mm512_maskz_loadu_ps(m, b + c));
      y = _mm512_max_ps(y, zero);
      if constexpr (std::is_same_v<out_t, float>) {
        _mm512_mask_storeu_ps(out + c, m, y);
      } else {
        // float -> bfloat16, round to nearest even (finite inputs: NaN/inf are rejected upstream).
        const __m512i bits = _mm512_castps_si512(y);
        const __m512i lsb = _mm512_and_si512(_mm512_srli_epi32(bits, 16), _mm512_set1_epi32(1));
        const __m512i rounded = _mm512_add_epi32(_mm512_add_epi32(bits, _mm512_set1_epi32(0x7FFF)), lsb);
        const __m256i h = _mm512_cvtepi32_epi16(_mm512_srli_epi32(rounded, 16));
        _mm256_mask_storeu_epi16(reinterpret_cast<uint16_t*>(out) + c, m, h);
      }
    }
  }
}
#else
template <typename out_t>
void ln_relu_rows(const float* src, int64_t ld, out_t* dst, int64_t rows, int64_t k, const float* __restrict g,
                  const float* __restrict b, float eps, bool centered) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* row = src + r * ld;
    out_t* out = dst + r * k;
    float sum = 0.f;
    if (!centered)
      for (int64_t c = 0; c < k; ++c) sum += row[c];
    const float mean = sum / k;
    float sq = 0.f;
    for (int64_t c = 0; c < k; ++c) sq += (row[c] - mean) * (row[c] - mean);
    const float rstd = 1.0f / std::sqrt(sq / k + eps);
    for (int64_t c = 0; c < k; ++c) {
      const float v = std::max((row[c] - mean) * rstd * g[c] + b[c], 0.f);
      if constexpr (std::is_same_v<out_t, float>) {
        out[c] = v;
      } else {
        uint32_t bits;
        std::memcpy(&bits, &v, 4);
        reinterpret_cast<uint16_t*>(out)[c] = static_cast<uint16_t>((bits + 0x7FFFu + ((bits >> 16) & 1u)) >> 16);
      }
    }
  }
}
#endif

// Running max / arg-max over rows; `idx` holds row numbers as floats (exact below 2^24 points).
void max_update(const float* __restrict y, int64_t rows, int64_t k, int64_t row0, float* __restrict best,
                float* __restrict idx) {
  for (int64_t r = 0; r < rows; ++r) {
    const float* __restrict row = y + r * k;
    const float rr = static_cast<float>(row0 + r);
#pragma omp simd
    for (int64_t c = 0; c < k; ++c) {
      const bool m = row[c] > best[c];  // strictly greater: the first arg-max wins, as in torch.max
      best[c] = m ? row[c] : best[c];
      idx[c] = m ? rr : idx[c];
    }
  }
}

}  // namespace

constexpr int64_t kPanel = 64;

int64_t round16(int64_t k) { return (k + 15) / 16 * 16; }

// (F, Cin, Cout) float32 -> bfloat16 in the layout oneDNN's AMX brgemm reads: output channels padded with
// zero columns to a multiple of 16, cut into panels of at most 64 columns (the kernel accepts 16, 32, 48
// or 64), each panel VNNI-packed (pairs along Cin). Returned flat as (F, Cin * round16(Cout)).
at::Tensor pack_bf16_weight(const at::Tensor& w) {
  TORCH_CHECK(w.dim() == 3 && w.scalar_type() == at::kFloat, "pack_bf16_weight: expected float32 (F, Cin, Cout)");
  TORCH_CHECK(w.size(1) % 2 == 0, "pack_bf16_weight: Cin must be even for VNNI packing, got ", w.size(1));
  TORCH_CHECK(at::native::cpublas::could_pack(at::kBFloat16), "pack_bf16_weight: this CPU has no bf16 brgemm");
  const int64_t F = w.size(0), cin = w.size(1), k = w.size(2), kp = round16(k);
  at::Tensor wb = at::zeros({F, cin, kp}, w.options().dtype(at::kBFloat16));
  wb.narrow(2, 0, k).copy_(w);
  at::Tensor packed = at::empty({F, cin * kp}, wb.options());
  for (int64_t f = 0; f < F; ++f) {
    for (int64_t c0 = 0; c0 < kp; c0 += kPanel) {
      const int64_t nb = std::min(kPanel, kp - c0);
      at::Tensor panel = wb[f].narrow(1, c0, nb).contiguous();
      at::native::cpublas::pack(cin, nb, nb, nb, at::kBFloat16, at::kBFloat16, panel.data_ptr(),
                                packed[f].data_ptr<at::BFloat16>() + cin * c0);
    }
  }
  return packed;
}

bool bf16_supported() { return at::native::cpublas::could_pack(at::kBFloat16); }

// points (F, B, N, C) float32 contiguous; params = [w, g (F, 1, Cout), b (F, 1, Cout)] per layer, where w
// is float32 (F, Cin, Cout), or, for a layer after the first, the output of pack_bf16_weight: that layer
// multiplies in bfloat16 on AMX with float32 accumulation (LayerNorm, ReLU and the max stay float32).
// `centered`: see ln_relu_rows. Returns pooled (F, B, Cout) float32 and the arg-max point of each
// pooled channel (F, B, Cout) int64.
std::tuple<at::Tensor, at::Tensor> pointnet_max_forward(const at::Tensor& points, at::TensorList params,
                                                        int64_t block_rows, int64_t segments, double eps,
                                                        bool centered) {
  TORCH_CHECK(points.dim() == 4 && points.scalar_type() == at::kFloat && points.is_contiguous() &&
                  points.device().is_cpu(),
              "pointnet_max_forward: points must be a contiguous float32 CPU tensor (F, B, N, C), got ",
              points.sizes(), " ", points.scalar_type());
  TORCH_CHECK(!params.empty() && params.size() % 3 == 0, "pointnet_max_forward: params must be [w, g, b] * layers");
  TORCH_CHECK(block_rows > 0, "pointnet_max_forward: block_rows must be positive");
  const int64_t F = points.size(0), B = points.size(1), N = points.size(2), C = points.size(3);
  TORCH_CHECK(N > 0, "pointnet_max_forward: empty point cloud");
  const int64_t L = static_cast<int64_t>(params.size()) / 3;
  std::vector<int64_t> widths, ld_acc;  // output channels; row stride of the layer's matmul output
  std::vector<bool> packed;
  std::vector<const float*> gamma, beta;
  int64_t cin = C, kmax = 0;
  for (int64_t l = 0; l < L; ++l) {
    const at::Tensor &w = params[3 * l], &g = params[3 * l + 1], &b = params[3 * l + 2];
    TORCH_CHECK(g.dim() == 3 && g.size(0) == F && g.is_contiguous() && b.sizes() == g.sizes() && b.is_contiguous() &&
                    g.scalar_type() == at::kFloat && b.scalar_type() == at::kFloat,
                "pointnet_max_forward: layer ", l, " norm parameters must be contiguous float32 (", F, ", 1, K)");
    const int64_t k = g.size(2);
    const bool is_packed = w.scalar_type() == at::kBFloat16;
    if (is_packed) {
      TORCH_CHECK(l > 0 && w.dim() == 2 && w.size(0) == F && w.size(1) == cin * round16(k) && w.is_contiguous(),
                  "pointnet_max_forward: layer ", l, " bf16 weight must come from pack_bf16_weight, got ", w.sizes());
    } else {
      TORCH_CHECK(w.dim() == 3 && w.size(0) == F && w.size(1) == cin && w.size(2) == k &&
                      w.scalar_type() == at::kFloat && w.is_contiguous(),
                  "pointnet_max_forward: layer ", l, " weight must be contiguous float32 (", F, ", ", cin, ", ", k,
                  "), got ", w.sizes());
    }
    widths.push_back(k);
    packed.push_back(is_packed);
    ld_acc.push_back(is_packed ? round16(k) : k);
    kmax = std::max(kmax, round16(k));
    gamma.push_back(g.data_ptr<float>());
    beta.push_back(b.data_ptr<float>());
    cin = k;
  }
  const int64_t K = widths.back();
  const int64_t S = std::max<int64_t>(1, std::min(segments, N));
  const int64_t seg_len = (N + S - 1) / S;
  at::Tensor part_v = at::full({F, B, S, K}, -std::numeric_limits<float>::infinity(), points.options());
  at::Tensor part_i = at::zeros({F, B, S, K}, points.options());
  const float* P = points.data_ptr<float>();
  float* PV = part_v.data_ptr<float>();
  float* PI = part_i.data_ptr<float>();

  const float e = static_cast<float>(eps);
  at::parallel_for(0, F * B * S, 1, [&](int64_t begin, int64_t end) {
    bool used_amx = false;
    std::vector<float> acc(block_rows * kmax);          // matmul output, float32
    std::vector<float> act_f(block_rows * kmax);        // normalised activations, float32 path
    std::vector<at::BFloat16> act_b(block_rows * kmax);  // normalised activations, bfloat16 path
    for (int64_t t = begin; t < end; ++t) {
      const int64_t f = t / (B * S), b = (t / S) % B, s = t % S;
      const int64_t r0 = s * seg_len, r1 = std::min(N, r0 + seg_len);
      for (int64_t r = r0; r < r1; r += block_rows) {
        const int64_t rows = std::min(block_rows, r1 - r);
        // Layer l reads the points (l = 0), act_b (if it is packed: the layer before wrote bf16) or act_f.
        const float* in_f = P + ((f * B + b) * N + r) * C;
        int64_t ci = C;
        for (int64_t l = 0; l < L; ++l) {
          const int64_t k = widths[l];
          const at::Tensor& w = params[3 * l];
          const int64_t ld = ld_acc[l];
          if (packed[l]) {
            used_amx = true;
            const at::BFloat16* wf = w.data_ptr<at::BFloat16>() + f * ci * ld;
            for (int64_t c0 = 0; c0 < ld; c0 += kPanel) {
              const int64_t nb = std::min(kPanel, ld - c0);
              at::native::cpublas::brgemm(rows, nb, ci, ci, nb, ld, false, act_b.data(), wf + ci * c0,
                                          acc.data() + c0, true);
            }
          } else {
            at::native::cpublas::brgemm(rows, k, ci, ci, k, k, false, in_f, w.data_ptr<float>() + f * ci * k,
                                        acc.data(), false);
          }
          const float* g = gamma[l] + f * k;
          const float* bt = beta[l] + f * k;
          if (l + 1 == L) {
            ln_relu_rows(acc.data(), ld, act_f.data(), rows, k, g, bt, e, centered);
            const int64_t task = (f * B + b) * S + s;
            max_update(act_f.data(), rows, k, r, PV + task * K, PI + task * K);
          } else if (packed[l + 1]) {
            ln_relu_rows(acc.data(), ld, act_b.data(), rows, k, g, bt, e, centered);
          } else {
            ln_relu_rows(acc.data(), ld, act_f.data(), rows, k, g, bt, e, centered);
            in_f = act_f.data();
          }
          ci = k;
        }
      }
    }
    if (used_amx) at::native::cpublas::brgemm_release(true);  // release the AMX tile state
  });
  auto [vals, seg] = part_v.max(2);
  at::Tensor idx = part_i.gather(2, seg.unsqueeze(2)).squeeze(2).to(at::kLong);
  return {vals, idx};
}

TORCH_LIBRARY(fm_il, m) {
  m.def("pointnet_max_forward(Tensor points, Tensor[] params, int block_rows, int segments, float eps, bool centered)"
        " -> (Tensor, Tensor)");
  m.def("pack_bf16_weight(Tensor w) -> Tensor");
  m.def("bf16_supported() -> bool", &bf16_supported);
}

TORCH_LIBRARY_IMPL(fm_il, CPU, m) {
  m.impl("pointnet_max_forward", &pointnet_max_forward);
  m.impl("pack_bf16_weight", &pack_bf16_weight);
}
