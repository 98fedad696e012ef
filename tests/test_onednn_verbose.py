"""benchmarks.onednn_verbose: oneDNN's own timings summed per step, from either log format."""

from __future__ import annotations

import pytest

from benchmarks import onednn_verbose

# One line of each format, as oneDNN 3.2 (ours) and oneDNN 3.12 (PyTorch's) print them.
OURS = ('onednn_verbose,exec,cpu,convolution,brgconv:avx2,forward_training,src_f32::blocked:acdb::f0'
        ' wei_f32:a:blocked:Acdb16a::f0 bia_f32::blocked:a::f0 dst_f32::blocked:acdb::f0,'
        'attr-scratchpad:user ,alg:convolution_direct,'
        'mb8_ic32oc32_ih96oh96kh3sh1dh0ph1_iw128ow128kw3sw1dw0pw1,25.5')
THEIRS = ('onednn_verbose,v1,primitive,exec,cpu,convolution,jit:avx2,backward_weights,'
          'src:f32::blocked:aBcd8b::f0 wei:f32::blocked:ABcd8a8b::f0,attr-scratchpad:user,'
          'alg:convolution_direct,mb8_g2ic64oc32_ih48oh48kh3sh1dh0ph1_iw64ow64kw3sw1dw0pw1,12.0')
REORDER = ('onednn_verbose,exec,cpu,reorder,jit:uni,undef,src_f32::blocked:cdba::f0 '
           'dst_f32::blocked:Acdb16a::f0,attr-scratchpad:user ,,32x15x3x3,0.5')


def test_both_formats_parse():
  ours = onednn_verbose.parse_line(OURS)
  assert ours == onednn_verbose.Execution(
      'convolution', 'brgconv:avx2', 'forward_training',
      'mb8_ic32oc32_ih96oh96kh3sh1dh0ph1_iw128ow128kw3sw1dw0pw1', 25.5)
  theirs = onednn_verbose.parse_line(THEIRS)
  assert (theirs.primitive, theirs.direction, theirs.ms) == ('convolution', 'backward_weights',
                                                             12.0)
  for other in ('onednn_verbose,info,cpu,isa:Intel AVX2', 'RESULT 1.2', '',
                'onednn_verbose,v1,primitive,info,template:operation,engine,primitive'):
    assert onednn_verbose.parse_line(other) is None


def test_convolution_flops_count_groups():
  assert onednn_verbose.convolution_flops(onednn_verbose.parse_line(OURS).problem) == (
      2 * 8 * 96 * 128 * 3 * 3 * 32 * 32)
  assert onednn_verbose.convolution_flops(onednn_verbose.parse_line(THEIRS).problem) == (
      2 * 8 * 48 * 64 * 3 * 3 * 64 * 32 / 2)
  assert onednn_verbose.convolution_flops('32x15x3x3') is None


def test_summary_is_per_step():
  executions = [onednn_verbose.parse_line(line) for line in (OURS, OURS, REORDER, THEIRS)]
  summary = onednn_verbose.summarize(executions, steps=2)
  assert summary['total_ms'] == pytest.approx((25.5 * 2 + 0.5 + 12.0) / 2)
  kinds = {(k['primitive'], k['direction']): k['ms'] for k in summary['kinds']}
  assert kinds[('convolution', 'forward_training')] == pytest.approx(25.5)
  first = summary['problems'][0]
  assert first['calls'] == 1 and first['ms'] == pytest.approx(25.5)
  assert first['gflops_per_s'] == pytest.approx(2 * 8 * 96 * 128 * 9 * 32 * 32 / 25.5e6)


def test_the_command_prints_tables_and_refuses_a_log_without_timings(tmp_path, capsys):
  log = tmp_path / 'run.log'
  log.write_text('\n'.join([OURS, 'other output', REORDER]) + '\n')
  assert onednn_verbose.main([str(log), '--steps', '1']) == 0
  text = capsys.readouterr().out
  assert '26 ms per step in oneDNN primitives' in text and '| forward_training |' in text
  log.write_text('no verbose lines\n')
  assert onednn_verbose.main([str(log), '--steps', '1']) == 2
  assert 'has no oneDNN execution lines' in capsys.readouterr().err
  assert onednn_verbose.main([str(tmp_path / 'missing.log'), '--steps', '1']) == 2
  assert onednn_verbose.main([str(log), '--steps', '0']) == 2
