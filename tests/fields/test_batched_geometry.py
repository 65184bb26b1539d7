"""The geometry of a batch runs side by side in threads; the fields equal the per-frame ones."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from gendp_protocols.synthetic import synthetic_observation
from gendp_server.fields import FieldsConfig
from gendp_server.fields.backbones import RGB_DESCRIPTOR_SPACE
from gendp_server.fields.pipeline import EmptyPointCloud, FieldsPipeline
from gendp_server.fields.references import ReferenceDescriptors

pytestmark = pytest.mark.timeout(300)

HW = (120, 160)


@pytest.fixture(scope="module")
def observations():
    return [synthetic_observation(4, *HW, seq=i, seed=20 + i, robot_id=f"r{i}") for i in range(4)]


def _refs() -> ReferenceDescriptors:
    rng = np.random.default_rng(3)
    return ReferenceDescriptors(["a", "b"], rng.normal(size=(2, 3)), RGB_DESCRIPTOR_SPACE)


@pytest.mark.parametrize(
    "config",
    [
        FieldsConfig(num_points=256),
        FieldsConfig(num_points=200, surface_threshold_m=None, voxel_size_m=0.004),
    ],
    ids=["default", "no_surface_filter"],
)
def test_threaded_batch_equals_per_frame(observations, config: FieldsConfig) -> None:
    one_by_one = FieldsPipeline(config, _refs(), geometry_threads=1)
    threaded = FieldsPipeline(config, _refs(), geometry_threads=4)
    want = [one_by_one.compute([o], with_colors=True)[0] for o in observations]
    for _ in range(2):  # a second batch reuses the pool and the ray cache
        got = threaded.compute(observations, with_colors=True)
        assert len(got) == len(want)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g.points, w.points)
            np.testing.assert_allclose(g.semantic, w.semantic, rtol=0, atol=1e-6)
            np.testing.assert_array_equal(g.colors, w.colors)
            assert g.semantic.shape == (config.num_points, 2) and g.semantic.max() > 0
    # different scenes, different clouds: the equality above is not between copies
    assert not np.array_equal(want[0].points, want[1].points)


def test_geometry_of_a_batch_runs_on_several_threads(observations) -> None:
    pipe = FieldsPipeline(FieldsConfig(num_points=128), _refs(), geometry_threads=4)
    seen: set[str] = set()
    inner = pipe.scene_points

    def recording(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        seen.add(threading.current_thread().name)
        return inner(*args, **kwargs)

    pipe.scene_points = recording  # type: ignore[method-assign]
    pipe.compute(observations)
    assert len(seen) >= 2 and all(n.startswith("gendp-geometry") for n in seen), seen
    seen.clear()
    pipe.compute(observations[:1])  # one observation: no pool
    assert seen == {threading.current_thread().name}


def test_an_empty_cloud_in_a_threaded_batch_names_its_observation(observations) -> None:
    pipe = FieldsPipeline(FieldsConfig(num_points=128), _refs(), geometry_threads=4)
    bad = observations[2].model_copy(
        update={
            "cameras": [
                c.model_copy(update={"depth": np.zeros_like(c.depth)})
                for c in observations[2].cameras
            ]
        }
    )
    batch = [observations[0], observations[1], bad, observations[3]]
    with pytest.raises(EmptyPointCloud, match=f"{bad.robot_id}/{bad.seq}"):
        pipe.compute(batch)
    with pytest.raises(ValueError, match="geometry_threads"):
        FieldsPipeline(FieldsConfig(num_points=128), geometry_threads=0)
