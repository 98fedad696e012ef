"""Official weight conversion, and equivalence with the authors' modules on their tensors
(GoalNet's and GoalNet-Det's)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import safetensors.numpy

from goalnet_jax import convert, heatmaps, models

TOLERANCE = dict(rtol=1e-4, atol=1e-4)


def nhwc(array):
  return np.transpose(array, (0, 2, 3, 1))


def weights_of(reference, *prefixes):
  """The official state dict inside the reference (``io.*`` tensors left out)."""
  return {k: v for k, v in reference.items()
          if not k.startswith('io.') and (not prefixes or k.startswith(prefixes))}


@pytest.fixture(scope='session')
def converted(official_reference):
  return convert.from_official(weights_of(official_reference))


@pytest.fixture(scope='session')
def features(converted, official_reference):
  x = nhwc(official_reference['io.traj_in']).astype(np.float32)
  return models.GoalNet().apply(converted['model'], x, method=models.GoalNet.encode)


def test_converted_structure(converted):
  assert set(converted) == {'model', 'bbox'}
  assert set(converted['model']['params']) == {'trunk', 'head', 'encoder', 'goal_decoder',
                                               'traj_decoder'}
  assert 'fc1_0' in converted['bbox']['params']
  leaves = [converted['model'], converted['bbox']]
  assert all(leaf.dtype == np.float32 for leaf in jax.tree_util.tree_leaves(leaves))


@pytest.mark.parametrize('level', range(6))
def test_encoder_features(features, official_reference, level):
  np.testing.assert_allclose(features[level],
                             nhwc(official_reference[f'io.encoder_feature_{level}']), **TOLERANCE)


def test_goal_logits(converted, features, official_reference):
  logits = models.GoalNet().apply(converted['model'], features, method=models.GoalNet.decode_goal)
  np.testing.assert_allclose(logits, nhwc(official_reference['io.goal_logits']), **TOLERANCE)


def test_traj_logits_and_soft_argmax(converted, features, official_reference):
  goal_map = nhwc(official_reference['io.waypoint_map']).astype(np.float32)
  logits = models.GoalNet().apply(converted['model'], features, goal_map,
                                  method=models.GoalNet.decode_traj)
  np.testing.assert_allclose(logits, nhwc(official_reference['io.traj_logits']), **TOLERANCE)
  np.testing.assert_allclose(heatmaps.soft_argmax(logits),
                             official_reference['io.traj_softargmax'], **TOLERANCE)


def test_convnext_trunk(converted, official_reference):
  image = nhwc(official_reference['io.image_in']).astype(np.float32)
  out = models.ConvNeXtTiny().apply({'params': converted['model']['params']['trunk']}, image)
  np.testing.assert_allclose(out, nhwc(official_reference['io.convnext_features']), **TOLERANCE)


def test_scene_features_take_the_normalised_image(converted, official_reference):
  image = nhwc(official_reference['io.image_in']).astype(np.float32)
  expected = nhwc(official_reference['io.scene_features'])
  model = models.GoalNet()
  out = model.apply(converted['model'], image, method=models.GoalNet.scene_features)
  np.testing.assert_allclose(out, expected, **TOLERANCE)
  # encoder_input takes [0, 1] RGB and normalises it itself.
  rgb = image * np.array(models.IMAGENET_STD) + np.array(models.IMAGENET_MEAN)
  obs = np.zeros(image.shape[:3] + (models.OBSERVED_STEPS,), np.float32)
  x = model.apply(converted['model'], obs, rgb, method=models.GoalNet.encoder_input)
  np.testing.assert_allclose(x[..., :models.SCENE_CHANNELS], expected, **TOLERANCE)


DET_PREFIXES = ('encoder.', 'decoder.')


@pytest.fixture(scope='session')
def det_converted(official_det_reference):
  return convert.from_official(weights_of(official_det_reference, *DET_PREFIXES))


@pytest.fixture(scope='session')
def det_features(det_converted, official_det_reference):
  x = nhwc(official_det_reference['io.traj_in']).astype(np.float32)
  return models.GoalNetDet().apply(det_converted['model'], x, method=models.GoalNetDet.encode)


def test_det_converted_structure_and_parameter_counts(det_converted, official_det_reference):
  assert det_converted['bbox'] is None
  params = det_converted['model']['params']
  assert set(params) == {'encoder', 'decoder'}
  counts = [models.parameter_count(params[name]) for name in ('encoder', 'decoder')]
  assert counts == official_det_reference['io.param_counts_encoder_decoder'].tolist()
  assert counts == [228_672, 915_410]


@pytest.mark.parametrize('level', range(6))
def test_det_encoder_features(det_features, official_det_reference, level):
  np.testing.assert_allclose(det_features[level],
                             nhwc(official_det_reference[f'io.encoder_feature_{level}']),
                             **TOLERANCE)


def test_det_logits_and_soft_argmax(det_converted, det_features, official_det_reference):
  logits = models.GoalNetDet().apply(det_converted['model'], det_features,
                                     method=models.GoalNetDet.decode)
  np.testing.assert_allclose(logits, nhwc(official_det_reference['io.traj_logits']), **TOLERANCE)
  np.testing.assert_allclose(heatmaps.soft_argmax(logits),
                             official_det_reference['io.traj_softargmax'], **TOLERANCE)


def test_det_round_trip_with_the_scene_and_bbox_modules(official_reference,
                                                        official_det_reference):
  # The authors' det state dict: its encoder and decoder, and the scene and bbox modules,
  # which are GoalNet's.
  shared = weights_of(official_reference, 'feature_extract_.', 'feature_extract_trans.',
                      'bbox_wh.')
  state_dict = {**weights_of(official_det_reference, *DET_PREFIXES), **shared}
  converted = convert.from_official(state_dict)
  assert set(converted['model']['params']) == {'trunk', 'head', 'encoder', 'decoder'}
  back = convert.to_official(converted['model'], converted['bbox'])
  assert set(back) == set(state_dict)
  for key, value in state_dict.items():
    np.testing.assert_array_equal(back[key], value.astype(np.float32), err_msg=key)


def test_det_and_goalnet_keys_do_not_mix(official_reference, official_det_reference):
  mixed = {**weights_of(official_det_reference, *DET_PREFIXES),
           **weights_of(official_reference, 'goal_decoder.')}
  with pytest.raises(convert.ConversionError, match=r'unexpected keys: goal_decoder\.'):
    convert.from_official(mixed)


def test_bbox_module(converted, official_reference):
  out = models.BBoxWH().apply(converted['bbox'], official_reference['io.bbox_in'])
  expected = official_reference['io.bbox_out']
  # Inputs are in pixels (up to ~1,700) and outputs up to ~3,900: float32 rounding of the
  # intermediate sums is ~1e-3 absolute, so the absolute tolerance scales with the outputs.
  np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def test_round_trip(official_reference, converted):
  state_dict = weights_of(official_reference)
  back = convert.to_official(converted['model'], converted['bbox'])
  assert set(back) == set(state_dict)
  for key, value in state_dict.items():
    assert back[key].shape == value.shape, key
    np.testing.assert_array_equal(back[key], value.astype(np.float32), err_msg=key)


def test_subsets_convert_alone(official_reference):
  bbox_only = convert.from_official(weights_of(official_reference, 'bbox_wh.'))
  assert bbox_only['model'] is None and bbox_only['bbox'] is not None
  encoder_only = convert.from_official(weights_of(official_reference, 'encoder.', 'traj_decoder.'))
  assert set(encoder_only['model']['params']) == {'encoder', 'traj_decoder'}
  assert encoder_only['bbox'] is None
  assert set(convert.to_official(encoder_only['model'])) == set(
      weights_of(official_reference, 'encoder.', 'traj_decoder.'))


def torchvision_layout(reference):
  """The trunk as torchvision's own ImageNet file names it (with its classifier)."""
  prefix = 'feature_extract_.'
  state_dict = {k[len(prefix):]: v for k, v in weights_of(reference, prefix).items()}
  state_dict['classifier.0.weight'] = np.ones(768, np.float32)
  state_dict['classifier.2.weight'] = np.zeros((1000, 768), np.float32)
  return state_dict


def test_torchvision_layout_gives_the_trunk(official_reference, converted, tmp_path):
  trunk = convert.from_official(torchvision_layout(official_reference))
  assert set(trunk['model']['params']) == {'trunk'} and trunk['bbox'] is None
  block = ('stage2_block8', 'pwconv1', 'kernel')
  got, want = trunk['model']['params']['trunk'], converted['model']['params']['trunk']
  for name in block:
    got, want = got[name], want[name]
  np.testing.assert_array_equal(got, want)
  path = tmp_path / 'convnext_tiny.safetensors'
  safetensors.numpy.save_file(torchvision_layout(official_reference), str(path))
  loaded = convert.load_trunk(path)
  np.testing.assert_array_equal(loaded['stem_conv']['kernel'],
                                converted['model']['params']['trunk']['stem_conv']['kernel'])


def test_errors_name_the_offending_keys(official_reference):
  state_dict = weights_of(official_reference, 'bbox_wh.')
  missing = {k: v for k, v in state_dict.items() if k != 'bbox_wh.fc4.5.bias'}
  with pytest.raises(convert.ConversionError,
                     match=r'missing keys of bbox_wh\.\*: bbox_wh\.fc4\.5\.bias'):
    convert.from_official(missing)
  with pytest.raises(convert.ConversionError, match=r'unexpected keys: bbox_wh\.fc5\.weight'):
    convert.from_official({**state_dict, 'bbox_wh.fc5.weight': np.zeros(3)})
  wrong = {**state_dict, 'bbox_wh.trans1.weight': np.zeros((150, 120))}
  with pytest.raises(convert.ConversionError,
                     match=r'bbox_wh\.trans1\.weight: got \(150, 120\), expected \(120, 150\)'):
    convert.from_official(wrong)


def test_to_official_names_missing_flax_parameters(converted):
  params = dict(converted['bbox']['params'])
  del params['trans2']
  with pytest.raises(convert.ConversionError, match='trans2/kernel'):
    convert.to_official(bbox={'params': params})


@pytest.mark.parametrize('suffix', ['.npz', '.safetensors'])
def test_readers(official_reference, tmp_path, suffix):
  state_dict = {k: v.astype(np.float32)
                for k, v in weights_of(official_reference, 'bbox_wh.').items()}
  path = tmp_path / f'weights{suffix}'
  if suffix == '.npz':
    np.savez(path, **state_dict)
  else:
    safetensors.numpy.save_file(state_dict, str(path))
  read = convert.read_state_dict(path)
  assert set(read) == set(state_dict)
  for key, value in state_dict.items():
    np.testing.assert_array_equal(read[key], value)


def test_torch_reader(official_reference, tmp_path):
  torch = pytest.importorskip('torch')
  state_dict = torchvision_layout(official_reference)
  path = tmp_path / 'convnext_tiny.pth'
  torch.save({k: torch.from_numpy(v.astype(np.float32)) for k, v in state_dict.items()}, path)
  read = convert.read_state_dict(path)
  assert set(read) == set(state_dict)
  assert set(convert.from_official(read)['model']['params']) == {'trunk'}


def test_unreadable_files(tmp_path):
  garbage = tmp_path / 'weights.npz'
  garbage.write_bytes(b'not a zip file')
  with pytest.raises(convert.ConversionError, match='weights.npz: cannot read'):
    convert.read_state_dict(garbage)
  with pytest.raises(convert.ConversionError, match='no such file'):
    convert.read_state_dict(tmp_path / 'absent.safetensors')
  other = tmp_path / 'weights.h5'
  other.write_bytes(b'')
  with pytest.raises(convert.ConversionError, match='unknown format'):
    convert.read_state_dict(other)


def test_cli_writes_an_orbax_checkpoint(official_reference, tmp_path, capsys):
  state_dict = weights_of(official_reference, 'bbox_wh.', 'feature_extract_trans.')
  source = tmp_path / 'official.npz'
  np.savez(source, **state_dict)
  destination = tmp_path / 'converted'
  assert convert.main([str(source), str(destination)]) == 0
  restored = convert.load_checkpoint(destination)
  assert set(restored) == {'model', 'bbox'}
  assert set(restored['model']['params']) == {'head'}
  back = convert.to_official(restored['model'], restored['bbox'])
  for key, value in state_dict.items():
    np.testing.assert_array_equal(back[key], value.astype(np.float32), err_msg=key)
  assert convert.main([str(source), str(destination)]) == 2  # refuses to overwrite
  assert 'already exists' in capsys.readouterr().err


def test_cli_reports_a_bad_file(tmp_path, capsys):
  source = tmp_path / 'broken.safetensors'
  source.write_bytes(b'\x00' * 16)
  assert convert.main([str(source), str(tmp_path / 'out')]) == 2
  assert 'broken.safetensors: cannot read' in capsys.readouterr().err
  assert not (tmp_path / 'out').exists()


def test_cli_names_the_file_with_wrong_keys(tmp_path, capsys):
  source = tmp_path / 'other.npz'
  np.savez(source, **{'classifier.weight': np.zeros(3)})
  assert convert.main([str(source), str(tmp_path / 'out')]) == 2
  assert 'other.npz: unexpected keys: classifier.weight' in capsys.readouterr().err


def test_bbox_module_is_exact_in_float64(official_reference):
  """In float64 the bbox module matches the float64 reference to rounding: its scaled float32
  tolerance above is float32 rounding, not an approximation in the port."""
  with jax.enable_x64(True):
    converted = convert.from_official(weights_of(official_reference, 'bbox_wh.'),
                                      dtype=np.float64)
    out = models.BBoxWH(dtype=jnp.float64).apply(converted['bbox'],
                                                 official_reference['io.bbox_in'])
    assert out.dtype == jnp.float64
    np.testing.assert_allclose(out, official_reference['io.bbox_out'], rtol=1e-10)
