import os
from pathlib import Path

import h5py
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DVLA_SHARED", REPO.parent / "shared"))
LIBERO_RAW = SHARED / "libero" / "raw" / "libero_object"
LIBERO_ASSETS = SHARED / "libero" / "assets"


@pytest.fixture(scope="session")
def libero_raw() -> Path:
    if not LIBERO_RAW.is_dir():
        pytest.fail(f"LIBERO fixture missing at {LIBERO_RAW} (set DVLA_SHARED to the shared/ folder)")
    return LIBERO_RAW


@pytest.fixture(scope="session")
def libero_assets() -> Path:
    return LIBERO_ASSETS


@pytest.fixture(scope="session")
def libero_regenerated(tmp_path_factory, libero_raw, libero_assets):
    """The LIBERO fixture regenerated once per test session with the defaults (3 episodes,
    405 frames); its `.out` is the dataset. Read-only: copy it before changing it."""
    from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage

    out = tmp_path_factory.mktemp("libero") / "dataset"
    return RegenerateStage(RegenerateConfig(raw=libero_raw, out=out, libero_assets=libero_assets, workers=2)).run()


@pytest.fixture(scope="session")
def libero_dataset(libero_regenerated) -> Path:
    """Path of the session's regenerated LIBERO dataset (read-only)."""
    assert libero_regenerated.ok, libero_regenerated.errors
    return libero_regenerated.out


@pytest.fixture(scope="session")
def lift_demo_file() -> Path:
    from dvla_data.sources.demo_files import robosuite_lift_demo_file

    return robosuite_lift_demo_file()


def copy_demos(src: Path, dst: Path, keys: dict[str, str], drop: dict[str, list[str]] | None = None) -> Path:
    """A new demo file with `data` attrs of `src` and demos renamed {new_key: src_key}, minus
    the datasets listed in `drop[new_key]`."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
        data = fout.create_group("data")
        for k, v in fin["data"].attrs.items():
            data.attrs[k] = v
        for new, old in keys.items():
            fin.copy(fin["data"][old], data, name=new)
            for name in (drop or {}).get(new, []):
                del data[new][name]
    return dst


@pytest.fixture
def lift_one_demo(tmp_path, lift_demo_file) -> Path:
    """robosuite's shortest Lift demo alone (demo_3: 392 steps, 213 kept)."""
    return copy_demos(lift_demo_file, tmp_path / "raw" / "lift_one.hdf5", {"demo_1": "demo_3"})
