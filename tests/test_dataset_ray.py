"""``engine="ray"``: the same dataset as the local engine, on a local Ray of 2 CPUs (one session)."""

from __future__ import annotations

import pytest

import batchik

from .test_dataset import same_dataset

ray = pytest.importorskip("ray")

SETTINGS = dict(shard_size=40, batch_size=20, seeds_per_target=4, seed=11, progress="none")


@pytest.fixture(scope="module")
def ray_session():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_gives_the_local_dataset_and_resumes_it(ray_session, tmp_path):
    local = tmp_path / "local"
    batchik.generate_dataset("ur5", 100, local, workers=1, **SETTINGS)
    on_ray = tmp_path / "ray"
    info = batchik.generate_dataset("ur5", 100, on_ray, engine="ray", **SETTINGS)
    assert info.shards_written == 3
    same_dataset(local, on_ray)
    assert ray.is_initialized()  # a session it did not start is left running

    # A Ray run resumes a dataset the local engine started (the engine is not a setting).
    (on_ray / "data" / "shard-00001.parquet").unlink()
    info = batchik.generate_dataset("ur5", 100, on_ray, engine="ray", **SETTINGS)
    assert (info.shards_kept, info.shards_written) == (2, 1)
    same_dataset(local, on_ray)


def test_ray_all_solutions_equal_local(ray_session, tmp_path):
    settings = {**SETTINGS, "solutions": "all", "seeds_per_target": 8}
    batchik.generate_dataset("panda", 40, tmp_path / "local", workers=1, **settings)
    batchik.generate_dataset("panda", 40, tmp_path / "ray", engine="ray", **settings)
    same_dataset(tmp_path / "local", tmp_path / "ray")


def test_ray_workers_get_the_collision_settings_and_write_the_local_dataset(ray_session, tmp_path):
    """The Panda in the cell of tests/test_collision_dataset.py (its SMALL settings), on Ray and locally."""
    from batchik.datasets import read_manifest

    from .test_collision_dataset import SMALL

    local = tmp_path / "local"
    batchik.generate_dataset("panda", 40, local, **SMALL)
    batchik.generate_dataset("panda", 40, tmp_path / "ray", **{**SMALL, "workers": None, "engine": "ray"})
    assert batchik.read_dataset(local).equals(batchik.read_dataset(tmp_path / "ray"), check_metadata=True)
    assert read_manifest(tmp_path / "ray") == read_manifest(local)
