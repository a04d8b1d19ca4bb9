"""The procedural scene generator: exact geometry, a partition into instances, determinism."""

import numpy as np
import pytest
import torch

from surge.data.synthetic import SyntheticDataset, render_scene
from surge.geometry import depth_to_points


@pytest.mark.parametrize("seed,size", [(0, (48, 64)), (7, (64, 40)), (123, (33, 71))])
def test_points_reproject_to_the_reported_depth_and_pixels(seed, size):
    scene = render_scene(seed, *size)
    mask, points, depth, K = scene["mask"], scene["points"], scene["depth"], scene["intrinsics"]
    assert mask.any() and np.isfinite(points[mask]).all() and (depth[mask] > 0).all()
    assert np.isnan(points[~mask]).all() and np.isinf(depth[~mask]).all()
    np.testing.assert_array_equal(points[..., 2][mask], depth[mask])
    # Project the points with the generator's intrinsics: every point lands on its own pixel centre.
    h, w = size
    u = K[0, 0] * points[..., 0] / points[..., 2] + K[0, 2]
    v = K[1, 1] * points[..., 1] / points[..., 2] + K[1, 2]
    jj, ii = np.meshgrid((np.arange(w) + 0.5) / w, (np.arange(h) + 0.5) / h)
    np.testing.assert_allclose(u[mask], jj[mask], atol=1e-5)
    np.testing.assert_allclose(v[mask], ii[mask], atol=1e-5)
    # And the project's unprojection gives the points back.
    again = depth_to_points(torch.from_numpy(np.where(mask, depth, 1.0)), torch.from_numpy(K)).numpy()
    np.testing.assert_allclose(again[mask], points[mask], rtol=1e-5, atol=1e-6)


def test_instances_partition_the_valid_pixels():
    for seed in range(6):
        scene = render_scene(seed, 40, 56)
        ids, mask = scene["instances"], scene["mask"]
        assert ids.dtype == np.int32
        assert ((ids > 0) == mask).all()  # every valid pixel in exactly one instance, no other pixel
        present = np.unique(ids[mask])
        np.testing.assert_array_equal(present, np.arange(1, len(present) + 1))


def test_scenes_vary_and_contain_thin_structures():
    sizes, invalid, thin = set(), 0, 0
    for seed in range(20):
        scene = render_scene(seed, 64, 64)
        sizes.add(round(float(scene["intrinsics"][0, 0]), 3))
        invalid += int((~scene["mask"]).any())
        ids = scene["instances"]
        areas = np.bincount(ids.ravel())[1:]
        thin += int((areas[areas > 0] < 0.01 * ids.size).any())
    assert len(sizes) == 20  # random focal lengths
    assert invalid > 0 and thin > 10  # sky in outdoor scenes; poles, legs and wires are small


def test_deterministic_from_seed():
    a, b, c = render_scene(5, 32, 48), render_scene(5, 32, 48), render_scene(6, 32, 48)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["image"], c["image"])


def test_dataset_samples_and_sizes():
    data = SyntheticDataset(4, seed=1, size=(24, 32))
    sample = data[2]
    assert sample["image"].shape == (3, 24, 32) and sample["points"].shape == (24, 32, 3)
    assert sample["image"].dtype == torch.float32 and 0 <= sample["image"].min() and sample["image"].max() <= 1
    other = data.sample(2, 40, 20)
    assert other["points"].shape == (40, 20, 3)
    with pytest.raises(IndexError, match="out of range"):
        data[4]
    with pytest.raises(ValueError, match="height and width"):
        render_scene(0, 2, 10)


def test_render_cache_returns_the_uncached_samples_and_keeps_them_apart(monkeypatch):
    from surge.data import synthetic

    data = SyntheticDataset(3, seed=int(torch.randint(0, 1000, ())))
    plain = [data.sample(i, 24, 20) for i in range(3)]
    renders = []
    monkeypatch.setattr(synthetic, "render_scene", lambda *a: renders.append(a) or render_scene(*a))
    with synthetic.render_cache(2 * 2**20):
        first = [data.sample(i, 24, 20) for i in range(3)]
        first[0]["points"].add_(1.0)  # a caller's in-place edit must not reach the stored scene
        again = [data.sample(i, 24, 20) for i in (2, 0, 1)]
        data.sample(0, 30, 20)  # another size is another entry
    assert len(renders) == 4
    for got in (first[1:], [again[1], again[2], again[0]]):
        for a, b in zip(got, plain[1:] if len(got) == 2 else plain):
            for key in ("image", "points", "mask", "instances", "intrinsics"):
                assert torch.equal(a[key].nan_to_num(), b[key].nan_to_num()), key
    data.sample(0, 24, 20)  # outside the block: rendered again, nothing kept
    assert len(renders) == 5 and synthetic._CACHE.max_bytes == 0 and not synthetic._CACHE._scenes


def test_render_cache_drops_the_least_recently_used_past_its_bound(monkeypatch):
    from surge.data import synthetic

    data = SyntheticDataset(4, seed=3)
    renders = []
    monkeypatch.setattr(synthetic, "render_scene", lambda *a: renders.append(a[0]) or render_scene(*a))
    one_scene = sum(v.nbytes for v in render_scene(0, 16, 16).values())
    with synthetic.render_cache(2 * one_scene):
        for i in (0, 1, 0, 2, 0, 1):  # 2 evicts 1 (0 was used last); then 1 evicts 2
            data.sample(i, 16, 16)
    assert [r - data.scene_seed(0) for r in renders] == [0, 1, 2, 1]
    with pytest.raises(ValueError, match="max_bytes"):
        with synthetic.render_cache(-1):
            pass
