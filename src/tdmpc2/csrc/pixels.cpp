// The pixel encoder's random shift (DrQ-style augmentation, tdmpc2.nn.ShiftAug) as one copy per image row, for the
// CPU (tdmpc2.kernels builds this file together with layernorm.cpp).
//
// Why: the shift is an integer crop of the replicate-padded image. In torch it is a pad and two gathers; inductor
// compiles those into one loop of indirect loads that cost about 8 ns per element on a 2-core AMD EPYC, about a
// fifth of a model_size=5 pixel update (1,024 images of 9 x 64 x 64 per update, BENCHMARKS.md). Here each output
// row is the source row clamp(i + sy - pad) copied with the columns shifted by sx - pad: a memcpy for the columns
// that fall inside the image and the edge value repeated for those that fall into the padding, which is what
// replicate padding then cropping gives. A pure copy: the output equals the torch formulation bit for bit.
//
// x: (N, C, H, W) uint8 or float32, any strides with contiguous rows handled by a contiguous copy first;
// shifts: (N, 2) int64, per image (sx, sy) in [0, 2 pad]. Returns a contiguous tensor of x's dtype and shape.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstring>

namespace {

template <typename T>
void shift_rows(const T* src, T* dst, const int64_t* shifts, int64_t n, int64_t c, int64_t h, int64_t w,
                int64_t pad) {
  // One task per (image, channel) plane; at::parallel_for splits them over the intra-op threads.
  at::parallel_for(0, n * c, 16, [&](int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) {
      const int64_t img = p / c;
      const int64_t dx = shifts[2 * img] - pad, dy = shifts[2 * img + 1] - pad;
      const T* plane = src + p * h * w;
      T* out = dst + p * h * w;
      // Output columns [lo, hi) read source columns j + dx inside [0, w); the others repeat an edge column.
      const int64_t lo = std::clamp<int64_t>(-dx, 0, w), hi = std::clamp<int64_t>(w - dx, lo, w);
      for (int64_t i = 0; i < h; ++i) {
        const T* row = plane + std::clamp<int64_t>(i + dy, 0, h - 1) * w;
        T* o = out + i * w;
        std::fill(o, o + lo, row[0]);
        if (hi > lo) std::memcpy(o + lo, row + lo + dx, static_cast<size_t>(hi - lo) * sizeof(T));
        std::fill(o + hi, o + w, row[w - 1]);
      }
    }
  });
}

at::Tensor shift_crop(const at::Tensor& x_in, const at::Tensor& shifts_in, int64_t pad) {
  TORCH_CHECK(x_in.dim() == 4, "shift_crop: x must be (N, C, H, W), got ", x_in.sizes());
  TORCH_CHECK(x_in.scalar_type() == at::kByte || x_in.scalar_type() == at::kFloat,
              "shift_crop: x must be uint8 or float32, got ", x_in.scalar_type());
  TORCH_CHECK(shifts_in.dim() == 2 && shifts_in.size(0) == x_in.size(0) && shifts_in.size(1) == 2,
              "shift_crop: shifts must be (N, 2), got ", shifts_in.sizes());
  TORCH_CHECK(pad >= 0, "shift_crop: pad must be >= 0");
  const at::Tensor x = x_in.contiguous();
  const at::Tensor shifts = shifts_in.to(at::kLong).contiguous();
  const int64_t n = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3);
  at::Tensor out = at::empty_like(x, at::MemoryFormat::Contiguous);
  if (x.numel() == 0) return out;
  const int64_t* s = shifts.data_ptr<int64_t>();
  for (int64_t k = 0; k < 2 * n; ++k) {
    TORCH_CHECK(s[k] >= 0 && s[k] <= 2 * pad, "shift_crop: shifts must lie in [0, 2 * pad], got ", s[k]);
  }
  if (x.scalar_type() == at::kByte) {
    shift_rows(x.data_ptr<uint8_t>(), out.data_ptr<uint8_t>(), s, n, c, h, w, pad);
  } else {
    shift_rows(x.data_ptr<float>(), out.data_ptr<float>(), s, n, c, h, w, pad);
  }
  return out;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(tdmpc2, m) { m.def("shift_crop(Tensor x, Tensor shifts, int pad) -> Tensor"); }

TORCH_LIBRARY_IMPL(tdmpc2, CPU, m) { m.impl("shift_crop", &shift_crop); }
