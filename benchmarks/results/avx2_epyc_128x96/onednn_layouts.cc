// Times oneDNN conv fwd / bwd_data / bwd_weights for a shape with nhwc vs "any" activations.
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <vector>
#include "oneapi/dnnl/dnnl.hpp"
using namespace dnnl;
using tag = memory::format_tag; using dt = memory::data_type;
static double now() { return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count(); }
template <class F> double timeit(F f, int iters) { f(); double best = 1e9; for (int i = 0; i < iters; ++i) { double s = now(); f(); double t = now() - s; if (t < best) best = t; } return best; }
int main(int argc, char** argv) {
  int n = 8, h = atoi(argv[1]), w = atoi(argv[2]), c = atoi(argv[3]), o = atoi(argv[4]), k = atoi(argv[5]);
  bool any = atoi(argv[6]); int iters = 5;
  int pad = k / 2;
  engine eng(engine::kind::cpu, 0); stream s(eng);
  memory::dims src_d{n, c, h, w}, dst_d{n, o, h, w}, wei_d{o, c, k, k}, bia_d{o}, st{1, 1}, dl{0, 0}, pl{pad, pad};
  auto act = [&](memory::dims d) { return memory::desc(d, dt::f32, any ? tag::any : tag::nhwc); };
  memory::desc src = act(src_d), dst = act(dst_d), wei(wei_d, dt::f32, tag::any), bia(bia_d, dt::f32, tag::a);
  auto fpd = convolution_forward::primitive_desc(eng, prop_kind::forward_training, algorithm::convolution_direct, src, wei, bia, dst, st, dl, pl, pl);
  auto bdpd = convolution_backward_data::primitive_desc(eng, algorithm::convolution_direct, src, wei, dst, st, dl, pl, pl, fpd);
  auto bwpd = convolution_backward_weights::primitive_desc(eng, algorithm::convolution_direct, src, wei, bia, dst, st, dl, pl, pl, fpd);
  auto mk = [&](memory::desc d) { memory m(d, eng); float* p = (float*)m.get_data_handle(); for (size_t i = 0; i < d.get_size() / 4; ++i) p[i] = (i % 7) * 0.01f; return m; };
  memory x = mk(fpd.src_desc()), W = mk(fpd.weights_desc()), b = mk(bia), y = mk(fpd.dst_desc());
  memory dy = mk(bdpd.diff_dst_desc()), dx = mk(bdpd.diff_src_desc());
  memory dy2 = mk(bwpd.diff_dst_desc()), x2 = mk(bwpd.src_desc()), dW = mk(bwpd.diff_weights_desc()), db = mk(bia);
  convolution_forward f(fpd); convolution_backward_data bd(bdpd); convolution_backward_weights bw(bwpd);
  double flops = 2.0 * n * h * w * k * k * c * o;
  double tf = timeit([&] { f.execute(s, {{DNNL_ARG_SRC, x}, {DNNL_ARG_WEIGHTS, W}, {DNNL_ARG_BIAS, b}, {DNNL_ARG_DST, y}}); s.wait(); }, iters);
  double td = timeit([&] { bd.execute(s, {{DNNL_ARG_DIFF_DST, dy}, {DNNL_ARG_WEIGHTS, W}, {DNNL_ARG_DIFF_SRC, dx}}); s.wait(); }, iters);
  double tw = timeit([&] { bw.execute(s, {{DNNL_ARG_SRC, x2}, {DNNL_ARG_DIFF_DST, dy2}, {DNNL_ARG_DIFF_WEIGHTS, dW}, {DNNL_ARG_DIFF_BIAS, db}}); s.wait(); }, iters);
  // reorder cost nhwc <-> chosen src layout
  memory::desc nhwc(src_d, dt::f32, tag::nhwc); memory xu = mk(nhwc);
  double tr = 0; if (fpd.src_desc() != nhwc) { reorder r(xu, x); tr = timeit([&] { r.execute(s, xu, x); s.wait(); }, iters); }
  printf("%dx%d k%d %d->%d any=%d | fwd %s %.1f ms %.0f GF/s | bwd_d %s %.1f ms %.0f | bwd_w %s %.1f ms %.0f | src reorder %.2f ms\n", h, w, k, c, o, any,
         fpd.impl_info_str(), tf * 1e3, flops / tf / 1e9, bdpd.impl_info_str(), td * 1e3, flops / td / 1e9, bwpd.impl_info_str(), tw * 1e3, flops / tw / 1e9, tr * 1e3);
}
