"""The pillar map, augmentation and the grain pipeline on a cache of the real fixture."""

import copy

import cv2
import jax
import numpy as np
import pytest

from cftrack_jax.core import geometry
from cftrack_jax.core import types
from cftrack_jax.data import augment
from cftrack_jax.data import convert
from cftrack_jax.data import pipeline
from cftrack_jax.data import radar as radar_lib

F = types.RADAR_FIELD


@pytest.fixture(scope='module')
def cfg():
  c = convert.load_config('cftrack_jax/configs/synthetic_small.py')
  c.batch_size = 4
  return c


@pytest.fixture(scope='module')
def cache(tmp_path_factory, real_root, real_nusc, cfg):
  out = tmp_path_factory.mktemp('cache')
  convert.convert(str(real_root), 'v1.0-mini', out, ('CAM_FRONT',), cfg.data, progress=False,
                  nusc=real_nusc)
  return out


@pytest.fixture(scope='module')
def records(cache):
  (seq,) = convert.read_index(cache)
  return [convert.load_record(f'{seq["dir"]}/{f["file"]}') for f in seq['frames']]


# ----------------------------------------------------------------------------- pillar map
def _pc_dep_loop(radar, mask, calib, trans_output, out_size, dims=(1.5, 0.2, 0.2)):
  """docs/reference.md §2.3 written out point by point (CenterFusion's
  create_pc_pillars + _process_pc loop)."""
  wo, ho = out_size
  pc = []
  for p in radar[mask]:
    u, v = trans_output @ np.array([p[F['u']], p[F['v']], 1.0])
    if 0 < u < wo and 0 < v < ho:
      pc.append((u, v, p))
  h, w, l = dims
  whs = []
  for _, _, p in pc:
    corners = []
    for cx, cy, cz in [(l / 2, 0, w / 2), (l / 2, 0, -w / 2), (-l / 2, 0, -w / 2),
                       (-l / 2, 0, w / 2), (l / 2, -h, w / 2), (l / 2, -h, -w / 2),
                       (-l / 2, -h, -w / 2), (-l / 2, -h, w / 2)]:
      q = calib @ np.array([p[0] + cx, p[1] + cy, p[2] + cz, 1.0])
      x, y = trans_output @ np.array([q[0] / q[2], q[1] / q[2], 1.0])
      if 0 < x < wo and 0 < y < ho:
        corners.append((x, y))
    if len(corners) <= 1:
      whs.append((0.0, 0.0))
    else:
      c = np.array(corners)
      whs.append((c[:, 0].max() - c[:, 0].min(), c[:, 1].max() - c[:, 1].min()))
  out = np.zeros((ho, wo, 3), np.float32)
  for i in range(len(pc) - 1, -1, -1):
    u, v, p = pc[i]
    pw, ph = whs[i]
    b = np.round([max(v - ph, 0), v, max(u - pw / 2, 0), min(u + pw / 2, wo)]).astype(int)
    out[b[0]:b[1], b[2]:b[3]] = [p[F['z']], p[F['vx']], p[F['vz']]]
  return out


@pytest.mark.parametrize('input_size', [(224, 128), (800, 448)])
def test_pc_dep_matches_loop_on_real_radar(records, input_size):
  out_size = (input_size[0] // 4, input_size[1] // 4)
  painted = 0
  for rec in records[::10]:
    for c, s in [((800, 450), 1600), ((700, 500), 1300)]:
      t_out = geometry.get_affine_transform(c, s, out_size)
      got = radar_lib.pc_dep_map(rec['radar'], rec['radar_mask'], rec['calib'], t_out, out_size)
      want = _pc_dep_loop(rec['radar'], rec['radar_mask'], rec['calib'], t_out, out_size)
      np.testing.assert_array_equal(got, want)
      painted += (got[..., 0] > 0).sum()
  assert painted > 100


def test_pc_dep_matches_loop_on_random_points():
  rng = np.random.default_rng(0)
  calib = np.array([[1266.0, 0, 816, 0], [0, 1266, 491, 0], [0, 0, 1, 0]], np.float32)
  n = 300
  xyz = np.stack([rng.uniform(-20, 20, n), rng.uniform(-2, 3, n), rng.uniform(0.5, 60, n)], -1)
  uv = xyz @ calib[:, :3].T
  uv = uv[:, :2] / uv[:, 2:]
  radar = np.concatenate([xyz, rng.normal(size=(n, 2)), rng.normal(size=(n, 1)), uv], -1)
  radar = radar[np.argsort(radar[:, 2])].astype(np.float32)
  radar[5, 2] = radar[6, 2]   # a depth tie: the lower index wins in both
  mask = rng.random(n) < 0.9
  out_size = (56, 32)
  t_out = geometry.get_affine_transform((800, 450), 1600, out_size)
  got = radar_lib.pc_dep_map(radar, mask, calib, t_out, out_size)
  np.testing.assert_array_equal(got, _pc_dep_loop(radar, mask, calib, t_out, out_size))
  assert (got[..., 0] > 0).sum() > 50
  empty = radar_lib.pc_dep_map(radar, np.zeros(n, bool), calib, t_out, out_size)
  assert not empty.any()


# ----------------------------------------------------------------------------- train stream
def _leaves(batch):
  return jax.tree.leaves(batch)


def test_batches_have_fixed_shapes_and_dtypes(cfg, cache):
  it = pipeline.make_train_iterator(cfg, cache, split='mini_val', shard_index=0, shard_count=1)
  b = next(it)
  d = cfg.data
  hi, wi, ho, wo, o, n = d.input_h, d.input_w, d.input_h // 4, d.input_w // 4, d.max_objs, d.max_pc
  want = dict(image=((4, hi, wi, 3), np.uint8), pre_image=((4, hi, wi, 3), np.uint8),
              calib=((4, 3, 4), np.float32), trans_input=((4, 2, 3), np.float32),
              trans_output=((4, 2, 3), np.float32), radar=((4, n, 8), np.float32),
              radar_mask=((4, n), np.bool_), pc_dep=((4, ho, wo, 3), np.float32),
              cam_to_ego=((4, 4, 4), np.float32), ego_to_global=((4, 4, 4), np.float32),
              timestamp=((4,), np.float32), valid=((4,), np.bool_))
  for k, (shape, dtype) in want.items():
    a = getattr(b.frame, k)
    assert (a.shape, a.dtype) == (shape, dtype), k
  for boxes in (b.boxes, b.pre_boxes):
    assert boxes.bbox.shape == (4, o, 4) and boxes.cls.dtype == np.int32
    assert boxes.mask.dtype == np.bool_ and boxes.mask.any()
  assert b.aug_scale.shape == (4,) and b.frame.valid.all()
  assert np.all((b.frame.timestamp >= 0) & (b.frame.timestamp < 21))
  # pc_dep holds radar depths and the radar mask only keeps points on the output map.
  assert (b.frame.pc_dep[..., 0] > 0).any() and b.frame.pc_dep[..., 0].max() <= 60
  uv = geometry.affine_transform(b.frame.radar[..., [F['u'], F['v']]], b.frame.trans_output)
  inside = radar_lib.inside_map(uv, (wo, ho))
  assert np.all(inside[b.frame.radar_mask])


def test_deterministic_for_a_seed_and_resumable(cfg, cache):
  mk = lambda seed: pipeline.make_train_iterator(cfg, cache, split='mini_val', seed=seed,
                                                 shard_index=0, shard_count=1)
  a, b = mk(3), mk(3)
  first = next(a)
  for x, y in zip(_leaves(first), _leaves(next(b))):
    np.testing.assert_array_equal(x, y)
  assert not np.array_equal(first.frame.image, next(mk(4)).frame.image)
  next(a)
  state = a.get_state()
  want = next(a)
  c = mk(3)
  c.set_state(state)
  for x, y in zip(_leaves(want), _leaves(next(c))):
    np.testing.assert_array_equal(x, y)


def test_shards_are_disjoint(cfg, cache):
  seen = []
  for shard in range(2):
    it = pipeline.make_train_iterator(cfg, cache, split='mini_val', shard_index=shard,
                                      shard_count=2, batch_size=4, train=False, num_epochs=1)
    seen.append({float(t) for b in it for t in b.frame.timestamp})
  assert seen[0] and seen[1] and not seen[0] & seen[1]
  assert len(seen[0] | seen[1]) >= 40 - 8


def test_flip_is_consistent(cfg, records):
  """A white rectangle painted at box 0 ends up inside the flipped box mapped by trans_input."""
  rec = copy.copy(records[12])
  k = int(np.argmax(rec['boxes'].mask * (rec['boxes'].bbox[:, 2] - rec['boxes'].bbox[:, 0])))
  x1, y1, x2, y2 = rec['boxes'].bbox[k]
  img = np.zeros((900, 1600, 3), np.uint8)
  img[int(y1):int(y2), int(x1):int(x2)] = 255
  rec['image'] = cv2.imencode('.png', img)[1]
  aug = copy.deepcopy(cfg.data.aug)
  aug.shift, aug.color, aug.same_aug_pre = 0.0, False, True
  geo = pipeline.Geometry.from_config(cfg.data)
  ex = {}
  for flip in (0.0, 1.0):
    aug.flip = flip
    ex[flip] = pipeline.build_example(rec, rec, 0, geo, np.random.default_rng(0), aug)
  f, nf = ex[1.0], ex[0.0]
  bx = f['boxes']['bbox'][k]
  np.testing.assert_allclose(bx[[0, 2]], 1599 - np.array([x2, x1]), atol=1e-3)
  np.testing.assert_allclose(f['boxes']['center'][k, 0], 1599 - nf['boxes']['center'][k, 0],
                             atol=1e-3)
  np.testing.assert_allclose(f['boxes']['location'][k] * [-1, 1, 1], nf['boxes']['location'][k])
  np.testing.assert_allclose(np.cos(f['boxes']['alpha'][k]), -np.cos(nf['boxes']['alpha'][k]),
                             atol=1e-5)
  np.testing.assert_allclose(np.sin(f['boxes']['rot_y'][k]), np.sin(nf['boxes']['rot_y'][k]),
                             atol=1e-5)
  t_in = f['frame']['trans_input']
  (ix1, iy1), (ix2, iy2) = geometry.affine_transform(bx.reshape(2, 2), t_in)
  image = f['frame']['image']
  assert image[int(iy1) + 2:int(iy2) - 2, int(ix1) + 2:int(ix2) - 2].min() == 255
  assert image[:, :max(int(ix1) - 2, 0)].max() == 0 and image[:, int(ix2) + 3:].max() == 0
  # radar: u mirrored, x and vx negated, the rest unchanged.
  m = nf['frame']['radar_mask'] & f['frame']['radar_mask']
  assert m.sum() > 5
  fr, nr = f['frame']['radar'][m], nf['frame']['radar'][m]
  np.testing.assert_allclose(fr[:, F['u']], 1599 - nr[:, F['u']], atol=1e-3)
  np.testing.assert_allclose(fr[:, [F['x'], F['vx']]], -nr[:, [F['x'], F['vx']]])
  np.testing.assert_allclose(fr[:, [F['z'], F['vz'], F['v']]], nr[:, [F['z'], F['vz'], F['v']]])


def test_color_aug_is_deterministic_and_bounded():
  img = (np.arange(64 * 48 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
  a = augment.color_aug(np.random.default_rng(1), img)
  b = augment.color_aug(np.random.default_rng(1), img)
  np.testing.assert_array_equal(a, b)
  assert a.dtype == np.uint8 and not np.array_equal(a, img)


def test_pre_boxes_land_on_pre_image(cfg, records):
  """With a disturbed pre affine, trans_input maps pre_boxes where trans_input_pre maps them."""
  rec, pre = records[20], records[19]
  aug = copy.deepcopy(cfg.data.aug)
  aug.flip, aug.same_aug_pre, aug.pre_shift, aug.pre_scale = 0.0, False, 0.05, 0.2
  geo = pipeline.Geometry.from_config(cfg.data)
  rng = np.random.default_rng(5)
  ex = pipeline.build_example(rec, pre, 0, geo, rng, aug)
  # Replay the draws to recover the pre affine.
  rng = np.random.default_rng(5)
  rng.random()
  c, s, _ = augment.draw_affine(rng, aug, 1600, 900)
  c_pre, a_pre = augment.shift_scale(rng, c, s, aug.pre_shift, aug.pre_scale)
  t_pre = geometry.get_affine_transform(c_pre, s * a_pre, geo.input_size)
  m = pre['boxes'].mask
  want = geometry.affine_transform(pre['boxes'].center[m], t_pre)
  got = geometry.affine_transform(ex['pre_boxes']['center'][m], ex['frame']['trans_input'])
  np.testing.assert_allclose(got, want, atol=1e-2)
  assert not np.allclose(ex['pre_boxes']['center'][m], pre['boxes'].center[m], atol=1)


# ----------------------------------------------------------------------------- sequences
def test_load_sequences_from_cache_and_dataroot(cfg, cache, real_root):
  (a,) = pipeline.load_sequences(cache, 'v1.0-mini', 'mini_val', ('CAM_FRONT',), cfg, t_max=44)
  assert a.num_frames == 41 and len(a.sample_tokens) == 41 and a.scene_name == 'scene-0916'
  assert a.frames.image.shape == (44, 128, 224, 3) and a.boxes.bbox.shape == (44, 32, 4)
  np.testing.assert_array_equal(a.frames.valid, np.arange(44) < 41)
  np.testing.assert_array_equal(a.frames.pre_image[1:41], a.frames.image[:40])
  np.testing.assert_array_equal(a.frames.pre_image[0], a.frames.image[0])
  assert not a.boxes.mask[41:].any() and (a.boxes.cls[41:] == -1).all()
  stamps = np.array([f['timestamp'] for f in convert.read_index(cache)[0]['frames']])
  np.testing.assert_allclose(a.frames.timestamp[:41], (stamps - stamps[0]) * 1e-6, atol=1e-5)
  t_in = geometry.get_affine_transform((800, 450), 1600, (224, 128))
  np.testing.assert_allclose(a.frames.trans_input[3], t_in)
  (b,) = pipeline.load_sequences(real_root, 'v1.0-mini', 'mini_val', ('CAM_FRONT',), cfg)
  assert b.frames.image.shape[0] == 41 and b.sample_tokens == a.sample_tokens
  for x, y in zip(jax.tree.leaves(b.frames), jax.tree.leaves(a.frames)):
    np.testing.assert_array_equal(x, y[:41])
  assert pipeline.load_sequences(cache, 'v1.0-mini', 'mini_train', ('CAM_FRONT',), cfg) == []


def test_synthetic_world_through_the_same_pipeline(synth_root, synth_nusc, cfg, tmp_path):
  stats = convert.convert(str(synth_root), 'v1.0-mini', tmp_path, ('CAM_FRONT',), cfg.data,
                          progress=False, nusc=synth_nusc)
  lengths = sorted((sc['name'], sc['nbr_samples']) for sc in synth_nusc.scene)
  assert stats['samples_written'] == sum(n for _, n in lengths) and stats['sequences'] == 4
  b = next(pipeline.make_train_iterator(cfg, tmp_path, split='all', shard_index=0,
                                        shard_count=1))
  assert b.frame.image.shape == (4, 128, 224, 3) and b.boxes.mask.any()
  assert b.frame.radar_mask.any() and (b.frame.pc_dep[..., 0] > 0).any()
  seqs = pipeline.load_sequences(tmp_path, 'v1.0-mini', 'all', ('CAM_FRONT',), cfg)
  assert sorted((s.scene_name, s.num_frames) for s in seqs) == lengths
  assert {s.frames.valid.shape[0] for s in seqs} == {max(n for _, n in lengths)}  # padded to T
  assert all(not s.frames.valid[s.num_frames:].any() for s in seqs)


def _color_aug_steps(rng, image):
  """CenterNet's color_aug step by step on [0, 1] floats (the reference for the fused version)."""
  img = image.astype(np.float64) / 255
  gray = (0.299 * img[..., 2] + 0.587 * img[..., 1] + 0.114 * img[..., 0])[..., None]
  mean = gray.mean()
  for op in rng.permutation(3):
    t = 1.0 + rng.uniform(-0.4, 0.4)
    img = [img * t, img * t + mean * (1 - t), img * t + gray * (1 - t)][op]
  img = img + augment.EIG_VEC.astype(np.float64) @ (
      augment.EIG_VAL * rng.normal(scale=0.1, size=3).astype(np.float32))
  return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def test_color_aug_matches_step_by_step_reference():
  img = np.random.default_rng(2).integers(0, 256, (40, 56, 3)).astype(np.uint8)
  for seed in range(5):
    got = augment.color_aug(np.random.default_rng(seed), img).astype(int)
    want = _color_aug_steps(np.random.default_rng(seed), img).astype(int)
    assert np.abs(got - want).max() <= 1


@pytest.mark.slow
def test_worker_processes_resume(cfg, cache):
  """cfg.data.num_workers = 2: grain worker processes, same shapes, resumable state."""
  c = cfg.copy_and_resolve_references()
  c.data.num_workers = 2
  mk = lambda: pipeline.make_train_iterator(c, cache, split='mini_val', shard_index=0,
                                            shard_count=1)
  a = mk()
  next(a)
  state = a.get_state()
  want = next(a)
  b = mk()
  b.set_state(state)
  got = next(b)
  assert got.frame.image.shape == (4, 128, 224, 3)
  for x, y in zip(_leaves(want), _leaves(got)):
    np.testing.assert_array_equal(x, y)
