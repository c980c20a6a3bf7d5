// BehaviorVLA eq. 7 as one native call: the recurrent step of every causal three-stream block of
// the VBE (eq. 2-3: mambapy's ResidualBlock.step per stream; eq. 4: vision <-> action mutual
// attention; eq. 5: behavior -> [vision; action] attention), for B envs at once.
//
// Built on first use by policies/phase_kernel.py (torch.utils.cpp_extension.load). The weights
// come pre-folded from policies.vbe._FusedStep's recipe (RMSNorm / LayerNorm gains folded into the
// next projection, W_o W_v of eq. 4 as one matrix, 1/sqrt(d_head) in the query), row-major
// (out, in). The large projections are either fp32 or int8 with one fp32 scale per output row
// (symmetric, weight-only: activations stay fp32). Plain loops written so that the compiler
// vectorises them (-O3 -fopenmp-simd); nothing here is specific to one instruction set.

#include <torch/extension.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif
#if defined(__SSE__)
#include <xmmintrin.h>
#endif
#include <vector>

namespace {

// 16-float vectors in GCC/Clang's vector extensions: the compiler lowers them to the machine's
// widest registers (one zmm with AVX-512, two ymm with AVX2, four xmm with SSE or NEON).
constexpr int64_t V = 16;
typedef float vf __attribute__((vector_size(64)));
typedef int32_t vi __attribute__((vector_size(64)));
typedef int8_t vb __attribute__((vector_size(16)));

inline vf load(const float* p) {
  vf v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
inline vf load(const int8_t* p) {  // sign-extend 16 int8 and convert to float
#if defined(__AVX512F__)
  return (vf)_mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))));
#elif defined(__AVX2__)
  const __m256 lo = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p))));
  const __m256 hi = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p + 8))));
  vf v;
  std::memcpy(&v, &lo, sizeof lo);
  std::memcpy(reinterpret_cast<char*>(&v) + sizeof lo, &hi, sizeof hi);
  return v;
#else  // GCC 12 scalarises __builtin_convertvector from int8; this loop it vectorises
  vf v;
  for (int64_t i = 0; i < V; ++i) v[i] = static_cast<float>(p[i]);
  return v;
#endif
}
inline void store(float* p, vf v) { std::memcpy(p, &v, sizeof v); }
inline vf splat(float x) { return vf{} + x; }
inline float hsum(vf v) {
  float s = 0.0f;
  for (int64_t i = 0; i < V; ++i) s += v[i];
  return s;
}

// The few operations exp needs, for a float and for a 16-lane vector.
inline float clamp_exp_arg(float x) { return x < -87.0f ? -87.0f : (x > 88.0f ? 88.0f : x); }
inline vf clamp_exp_arg(vf x) {
  x = x < -87.0f ? splat(-87.0f) : x;
  return x > 88.0f ? splat(88.0f) : x;
}
inline int32_t round_half_away(float t) { return static_cast<int32_t>(t + (t < 0.0f ? -0.5f : 0.5f)); }
inline vi round_half_away(vf t) {
  return __builtin_convertvector(t + (t < 0.0f ? splat(-0.5f) : splat(0.5f)), vi);
}
inline float to_float(int32_t i) { return static_cast<float>(i); }
inline vf to_float(vi i) { return __builtin_convertvector(i, vf); }
template <typename I>
inline auto pow2(I n) {  // 2^n from the exponent bits, n in [-126, 127]
  const I e = (n + 127) << 23;
  decltype(to_float(n)) f;
  std::memcpy(&f, &e, sizeof f);
  return f;
}

// Cephes' expf: x = n ln2 + r, |r| <= ln2 / 2, degree-6 polynomial, times 2^n. About 1 ulp on
// the range used here; branch-free, one template for a float and for 16 lanes.
template <typename T>
inline T exp_t(T x) {
  x = clamp_exp_arg(x);
  const auto ni = round_half_away(x * 1.44269504088896341f);
  const T n = to_float(ni);
  T r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  T p = r * 1.9875691500e-4f + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  return p * pow2(ni);
}
inline float exp_f(float x) { return exp_t<float>(x); }
inline vf exp_v(vf x) { return exp_t<vf>(x); }

inline float silu_f(float x) { return x / (1.0f + exp_f(-x)); }

// torch.nn.functional.softplus (beta 1, threshold 20)
inline float softplus_f(float x) { return x > 20.0f ? x : std::log1p(exp_f(x)); }

// <r[i0:I], x[i0:I]>: the part of a row past the last full 16-lane vector.
template <typename W>
inline float dot_tail(const W* r, const float* x, int64_t i0, int64_t I) {
  float s = 0.0f;
  for (int64_t i = i0; i < I; ++i) s += static_cast<float>(r[i]) * x[i];
  return s;
}

// Four rows against x[b0 .. b0 + nb): each load of x[b] serves all four rows.
template <typename W>
inline void gemv4(const W* r0, int64_t I, const float* x, int64_t ldx, int64_t B, float out[][4],
                  int64_t b0, int64_t nb) {
  const int64_t Iv = I - I % V;
  const W* r1 = r0 + I;
  const W* r2 = r1 + I;
  const W* r3 = r2 + I;
  for (int64_t b = b0; b < b0 + nb && b < B; ++b) {
    const float* xb = x + b * ldx;
    vf a0{}, a1{}, a2{}, a3{};
    for (int64_t i = 0; i < Iv; i += V) {
      const vf xi = load(xb + i);
      a0 += load(r0 + i) * xi;
      a1 += load(r1 + i) * xi;
      a2 += load(r2 + i) * xi;
      a3 += load(r3 + i) * xi;
    }
    out[b - b0][0] = hsum(a0) + dot_tail(r0, xb, Iv, I);
    out[b - b0][1] = hsum(a1) + dot_tail(r1, xb, Iv, I);
    out[b - b0][2] = hsum(a2) + dot_tail(r2, xb, Iv, I);
    out[b - b0][3] = hsum(a3) + dot_tail(r3, xb, Iv, I);
  }
}

// y[b, o] (+)= scale[o] * <w[o, :], x[b, :]> + bias[o], for b < B. w (O, I) row-major, fp32 or
// int8 (converted to fp32 in registers); scale may be null (fp32 weights), bias may be null. With
// several envs, int8 rows are widened to fp32 once per 4-row block instead of once per env.
template <typename W>
void gemv(const W* w, const float* scale, const float* bias, const float* x, int64_t ldx, int64_t B,
          int64_t O, int64_t I, float* y, int64_t ldy, bool accumulate) {
  const int64_t Iv = I - I % V;
  auto finish = [&](int64_t b, int64_t o, float acc) {
    float& out = y[b * ldy + o];
    out = (accumulate ? out : 0.0f) + (scale ? scale[o] : 1.0f) * acc + (bias ? bias[o] : 0.0f);
  };
  constexpr int64_t BB = 16;  // envs per pass
  float acc[BB][4];
  thread_local std::vector<float> rows;  // reused across calls: no allocation per projection
  const bool widen = !std::is_same<W, float>::value && B > 1;
  if (widen && rows.size() < static_cast<size_t>(4 * I)) rows.resize(4 * I);
  int64_t o = 0;
  for (; o + 4 <= O; o += 4) {
    const W* r0 = w + o * I;
    if (widen) {
      for (int64_t i = 0; i < 4 * I; ++i) rows[i] = static_cast<float>(r0[i]);
    }
    for (int64_t b0 = 0; b0 < B; b0 += BB) {
      if (widen)
        gemv4<float>(rows.data(), I, x, ldx, B, acc, b0, BB);
      else
        gemv4<W>(r0, I, x, ldx, B, acc, b0, BB);
      for (int64_t b = b0; b < b0 + BB && b < B; ++b)
        for (int64_t j = 0; j < 4; ++j) finish(b, o + j, acc[b - b0][j]);
    }
  }
  for (; o < O; ++o) {
    const W* r0 = w + o * I;
    for (int64_t b = 0; b < B; ++b) {
      const float* xb = x + b * ldx;
      vf a0{};
      for (int64_t i = 0; i < Iv; i += V) a0 += load(r0 + i) * load(xb + i);
      finish(b, o, hsum(a0) + dot_tail(r0, xb, Iv, I));
    }
  }
}

// SiLU over n floats, 16 lanes at a time
void silu_inplace(float* x, int64_t n, const float* gate = nullptr) {
  int64_t i = 0;
  for (; i + V <= n; i += V) {
    const vf g = load((gate ? gate : x) + i);
    const vf s = g / (1.0f + exp_v(-g));
    store(x + i, gate ? load(x + i) * s : s);
  }
  for (; i < n; ++i) {
    const float g = gate ? gate[i] : x[i];
    x[i] = (gate ? x[i] : 1.0f) * silu_f(g);
  }
}

// LayerNorm without affine (its gain and bias are folded into the next projection).
void layer_norm(const float* x, int64_t D, float eps, float* out) {
  float mean = 0.0f;
#pragma omp simd reduction(+ : mean)
  for (int64_t i = 0; i < D; ++i) mean += x[i];
  mean /= static_cast<float>(D);
  float var = 0.0f;
#pragma omp simd reduction(+ : var)
  for (int64_t i = 0; i < D; ++i) var += (x[i] - mean) * (x[i] - mean);
  const float r = 1.0f / std::sqrt(var / static_cast<float>(D) + eps);
#pragma omp simd
  for (int64_t i = 0; i < D; ++i) out[i] = (x[i] - mean) * r;
}

const float* f32(const at::Tensor& t) { return t.numel() ? t.data_ptr<float>() : nullptr; }

// Per-layer parameter order (policies/phase_kernel.py::_LAYER_KEYS).
enum P {
  IN_W, IN_S, CONV_W, CONV_B, X_W, DT_W, DT_B, A_, DP, OUT_W, OUT_S, VA_W, VA_S, VA_B,
  Q_W, Q_S, Q_B, KV_W, KV_S, KV_B, O_W, O_S, O_B, N_PARAMS
};

template <typename W>
std::vector<at::Tensor> step_impl(const at::Tensor& x_in, const std::vector<at::Tensor>& hs,
                                  const std::vector<at::Tensor>& ins,
                                  const std::vector<at::Tensor>& params, int64_t n_state,
                                  int64_t dt_rank, int64_t n_heads, double rms_eps, double ln_eps) {
  const int64_t L = static_cast<int64_t>(hs.size());
  const int64_t B = x_in.size(1), D = x_in.size(2);
  const int64_t N = n_state, R = dt_rank, H = n_heads, dh = D / H;
  const int64_t ED = hs[0].size(2), K = ins[0].size(3) + 1, NX = R + 2 * N;
  const float eps = static_cast<float>(rms_eps), leps = static_cast<float>(ln_eps);

  at::Tensor x_t = x_in.clone();  // (3, B, D), updated in place layer by layer
  float* x = x_t.data_ptr<float>();
  std::vector<at::Tensor> out{x_t};
  std::vector<at::Tensor> new_h, new_in;
  new_h.reserve(L);
  new_in.reserve(L);

  std::vector<float> xs(B * D), xz(B * 2 * ED), xc(B * ED), dbc(B * NX), dt(B * ED), y(B * ED);
  std::vector<float> ln(2 * B * D), lnz(B * D), q(B * D), kv(2 * B * 2 * D), att(B * D), va(2 * B * D);

  for (int64_t l = 0; l < L; ++l) {
    const at::Tensor* p = &params[l * N_PARAMS];
    at::Tensor h_new = at::empty_like(hs[l]);
    at::Tensor in_new = at::empty_like(ins[l]);
    const float* h_old = hs[l].data_ptr<float>();
    const float* in_old = ins[l].data_ptr<float>();
    float* hn = h_new.data_ptr<float>();
    float* inn = in_new.data_ptr<float>();

    // ---- eq. 2-3: the Mamba residual block of each stream -------------------------------------
    for (int64_t s = 0; s < 3; ++s) {
      float* xs_in = x + s * B * D;
      for (int64_t b = 0; b < B; ++b) {  // RMSNorm (gain folded into in_proj)
        const float* xb = xs_in + b * D;
        float ss = 0.0f;
#pragma omp simd reduction(+ : ss)
        for (int64_t i = 0; i < D; ++i) ss += xb[i] * xb[i];
        const float r = 1.0f / std::sqrt(ss / static_cast<float>(D) + eps);
#pragma omp simd
        for (int64_t i = 0; i < D; ++i) xs[b * D + i] = xb[i] * r;
      }
      const W* in_w = p[IN_W].data_ptr<W>() + s * 2 * ED * D;
      const float* in_s = p[IN_S].numel() ? f32(p[IN_S]) + s * 2 * ED : nullptr;
      gemv<W>(in_w, in_s, nullptr, xs.data(), D, B, 2 * ED, D, xz.data(), 2 * ED, false);

      const float* conv_w = f32(p[CONV_W]) + s * ED * K;
      const float* conv_b = f32(p[CONV_B]) + s * ED;
      for (int64_t b = 0; b < B; ++b) {  // causal depthwise conv over [inputs, x_t], then SiLU
        const int64_t sb = s * B + b;
        const float* win = in_old + sb * ED * (K - 1);
        float* wout = inn + sb * ED * (K - 1);
        const float* xi = xz.data() + b * 2 * ED;
        float* xcb = xc.data() + b * ED;
        for (int64_t d = 0; d < ED; ++d) {
          const float* cw = conv_w + d * K;
          const float* wd = win + d * (K - 1);
          float acc = conv_b[d] + cw[K - 1] * xi[d];
          for (int64_t k = 0; k < K - 1; ++k) acc += cw[k] * wd[k];
          for (int64_t k = 0; k + 1 < K - 1; ++k) wout[d * (K - 1) + k] = wd[k + 1];
          wout[d * (K - 1) + K - 2] = xi[d];
          xcb[d] = acc;
        }
        silu_inplace(xcb, ED);
      }
      gemv<float>(f32(p[X_W]) + s * NX * ED, nullptr, nullptr, xc.data(), ED, B, NX, ED, dbc.data(),
                  NX, false);
      gemv<float>(f32(p[DT_W]) + s * ED * R, nullptr, f32(p[DT_B]) + s * ED, dbc.data(), NX, B, ED,
                  R, dt.data(), ED, false);
      const float* A = f32(p[A_]) + s * ED * N;
      const float* Dp = f32(p[DP]) + s * ED;
      for (int64_t b = 0; b < B; ++b) {  // selective scan, one step (ZOH with diagonal A)
        const int64_t sb = s * B + b;
        const float* Bm = dbc.data() + b * NX + R;
        const float* Cm = Bm + N;
        const float* xcb = xc.data() + b * ED;
        const float* g = xz.data() + b * 2 * ED + ED;
        float* dtb = dt.data() + b * ED;
        float* yb = y.data() + b * ED;
        const float* ho = h_old + sb * ED * N;
        float* hw = hn + sb * ED * N;
#pragma omp simd
        for (int64_t d = 0; d < ED; ++d) dtb[d] = softplus_f(dtb[d]);
        for (int64_t d = 0; d < ED; ++d) {
          const float dx = dtb[d] * xcb[d];
          const float* Ad = A + d * N;
          const float* hod = ho + d * N;
          float* hwd = hw + d * N;
          vf accv{};
          int64_t n = 0;
          for (; n + V <= N; n += V) {  // h = exp(dt A) h + dt B x (eq. 2-3), y = C h
            const vf hv = exp_v(load(Ad + n) * dtb[d]) * load(hod + n) + load(Bm + n) * dx;
            store(hwd + n, hv);
            accv += hv * load(Cm + n);
          }
          float acc = hsum(accv);
          for (; n < N; ++n) {
            const float hv = exp_f(dtb[d] * Ad[n]) * hod[n] + dx * Bm[n];
            hwd[n] = hv;
            acc += hv * Cm[n];
          }
          yb[d] = acc + Dp[d] * xcb[d];
        }
        silu_inplace(yb, ED, g);  // y * SiLU(z)
      }
      const W* out_w = p[OUT_W].data_ptr<W>() + s * D * ED;
      const float* out_s = p[OUT_S].numel() ? f32(p[OUT_S]) + s * D : nullptr;
      gemv<W>(out_w, out_s, nullptr, y.data(), ED, B, D, ED, xs_in, D, true);  // + residual
    }
    new_h.push_back(h_new);
    new_in.push_back(in_new);

    // ---- eq. 4: vision <-> action, one key each, simultaneous ---------------------------------
    float* xv = x;
    float* xa = x + B * D;
    float* xzb = x + 2 * B * D;
    for (int64_t b = 0; b < B; ++b) {
      layer_norm(xa + b * D, D, leps, ln.data() + b * D);        // slot 0 reads norm_a(a)
      layer_norm(xv + b * D, D, leps, ln.data() + (B + b) * D);  // slot 1 reads norm_v(v)
    }
    for (int64_t j = 0; j < 2; ++j) {
      const W* w = p[VA_W].data_ptr<W>() + j * D * D;
      const float* sc = p[VA_S].numel() ? f32(p[VA_S]) + j * D : nullptr;
      gemv<W>(w, sc, f32(p[VA_B]) + j * D, ln.data() + j * B * D, D, B, D, D, va.data() + j * B * D,
              D, false);
    }
    for (int64_t i = 0; i < 2 * B * D; ++i) x[i] += va[i];

    // ---- eq. 5: behavior queries K_t = [vision; action] (two keys, multi-head) ----------------
    for (int64_t b = 0; b < B; ++b) {
      layer_norm(xzb + b * D, D, leps, lnz.data() + b * D);
      layer_norm(xv + b * D, D, leps, ln.data() + b * D);
      layer_norm(xa + b * D, D, leps, ln.data() + (B + b) * D);
    }
    gemv<W>(p[Q_W].data_ptr<W>(), p[Q_S].numel() ? f32(p[Q_S]) : nullptr, f32(p[Q_B]), lnz.data(), D,
            B, D, D, q.data(), D, false);
    gemv<W>(p[KV_W].data_ptr<W>(), p[KV_S].numel() ? f32(p[KV_S]) : nullptr, f32(p[KV_B]),
            ln.data(), D, 2 * B, 2 * D, D, kv.data(), 2 * D, false);
    for (int64_t b = 0; b < B; ++b) {
      const float* k0 = kv.data() + b * 2 * D;  // vision key / value
      const float* k1 = kv.data() + (B + b) * 2 * D;  // action key / value
      const float* qb = q.data() + b * D;
      float* ab = att.data() + b * D;
      for (int64_t hh = 0; hh < H; ++hh) {
        float s0 = 0.0f, s1 = 0.0f;
        for (int64_t i = hh * dh; i < (hh + 1) * dh; ++i) {
          s0 += k0[i] * qb[i];
          s1 += k1[i] * qb[i];
        }
        const float w0 = 1.0f / (1.0f + std::exp(s1 - s0));  // softmax over the two keys
        for (int64_t i = hh * dh; i < (hh + 1) * dh; ++i)
          ab[i] = k1[D + i] + w0 * (k0[D + i] - k1[D + i]);
      }
    }
    gemv<W>(p[O_W].data_ptr<W>(), p[O_S].numel() ? f32(p[O_S]) : nullptr, f32(p[O_B]), att.data(), D,
            B, D, D, xzb, D, true);
  }
  out.insert(out.end(), new_h.begin(), new_h.end());
  out.insert(out.end(), new_in.begin(), new_in.end());
  return out;
}

// The SSM state decays by exp(dt A) every step, so its entries drift into the subnormal range
// (|h| < 1.2e-38), where x86 arithmetic takes microcode assists: measured here, that alone
// doubled the int8 step (5.2 -> 2.5 ms). Flush subnormals to zero for the duration of the call
// (and restore the caller's mode): a change below 1.2e-38 in absolute value.
struct FlushDenormals {
#if defined(__SSE__)
  unsigned int saved = _mm_getcsr();
  FlushDenormals() { _mm_setcsr(saved | 0x8040); }  // FTZ (bit 15) | DAZ (bit 6)
  ~FlushDenormals() { _mm_setcsr(saved); }
#endif
};

// x (3, B, D) fp32 stream tokens; hs / ins: per layer (3, B, ED, N) and (3, B, ED, d_conv - 1);
// params: N_PARAMS tensors per layer. Returns [x_out, h_1..h_L, in_1..in_L] (new tensors; the
// inputs are not modified).
std::vector<at::Tensor> phase_step(const at::Tensor& x, const std::vector<at::Tensor>& hs,
                                   const std::vector<at::Tensor>& ins,
                                   const std::vector<at::Tensor>& params, int64_t n_state,
                                   int64_t dt_rank, int64_t n_heads, double rms_eps,
                                   double ln_eps) {
  TORCH_CHECK(x.dim() == 3 && x.size(0) == 3 && x.scalar_type() == at::kFloat && x.is_contiguous(),
              "x must be a contiguous float32 (3, B, D) tensor");
  TORCH_CHECK(!hs.empty() && hs.size() == ins.size() &&
                  params.size() == hs.size() * static_cast<size_t>(N_PARAMS),
              "need one h, one inputs and ", static_cast<int>(N_PARAMS), " params per layer");
  TORCH_CHECK(x.size(2) % n_heads == 0, "d_model must divide by n_heads");
  for (size_t l = 0; l < hs.size(); ++l) {
    TORCH_CHECK(hs[l].is_contiguous() && ins[l].is_contiguous() &&
                    hs[l].scalar_type() == at::kFloat && ins[l].scalar_type() == at::kFloat,
                "phase state tensors must be contiguous float32");
    TORCH_CHECK(hs[l].size(1) == x.size(1) && ins[l].size(1) == x.size(1), "batch mismatch");
    const at::Tensor& in_w = params[l * N_PARAMS + IN_W];
    const at::Tensor& conv_w = params[l * N_PARAMS + CONV_W];
    TORCH_CHECK(in_w.dim() == 3 && in_w.size(0) == 3 && in_w.size(2) == x.size(2) && conv_w.dim() == 3,
                "layer ", l, ": in_proj weights do not match d_model ", x.size(2));
    TORCH_CHECK(hs[l].dim() == 4 && hs[l].size(0) == 3 && 2 * hs[l].size(2) == in_w.size(1) &&
                    hs[l].size(3) == n_state && ins[l].dim() == 4 && ins[l].size(0) == 3 &&
                    ins[l].size(2) == hs[l].size(2) && ins[l].size(3) + 1 == conv_w.size(2),
                "layer ", l, ": the phase state does not match this VBE's sizes (make it with vbe.init_state)");
  }
  for (const auto& t : params) TORCH_CHECK(t.is_contiguous(), "params must be contiguous");
  TORCH_CHECK(params[IN_W].scalar_type() == at::kChar || params[IN_W].scalar_type() == at::kFloat,
              "weights must be float32 or int8");
  at::NoGradGuard no_grad;
  FlushDenormals ftz;
  if (params[IN_W].scalar_type() == at::kChar)
    return step_impl<int8_t>(x, hs, ins, params, n_state, dt_rank, n_heads, rms_eps, ln_eps);
  return step_impl<float>(x, hs, ins, params, n_state, dt_rank, n_heads, rms_eps, ln_eps);
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("phase_step", &phase_step, "BehaviorVLA eq. 7: one recurrent step of all VBE blocks");
}
