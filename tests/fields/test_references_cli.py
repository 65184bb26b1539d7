"""Reference descriptor files and the gendp-fields commands (make-references, pictures)."""

from __future__ import annotations

import json

import imageio.v3 as iio
import numpy as np
import pytest
from gendp_protocols.codec import encode
from gendp_protocols.synthetic import default_cameras
from gendp_server.fields import ReferenceDescriptors, ReferenceMismatch
from gendp_server.fields.backbones import RGB_CENTRE, RGB_DESCRIPTOR_SPACE
from gendp_server.fields.cli import main


def centred(color) -> np.ndarray:
    """The rgb backbone's descriptor of a uint8 colour."""
    return np.asarray(color, np.float32) / 255 - RGB_CENTRE


def test_reference_file_roundtrip_and_mismatch(tmp_path) -> None:
    refs = ReferenceDescriptors(
        ["mug handle", "knife"], np.arange(8, dtype=np.float32).reshape(2, 4), "dinov2@abc"
    )
    refs.save(tmp_path / "r")
    back = ReferenceDescriptors.load(tmp_path / "r", descriptor_space="dinov2@abc", feature_dim=4)
    assert back.names == refs.names and np.array_equal(back.descriptors, refs.descriptors)
    assert back.content_sha256() == refs.content_sha256()
    assert ReferenceDescriptors.from_dict(refs.to_dict()).content_sha256() == refs.content_sha256()
    with pytest.raises(ReferenceMismatch, match="descriptor_space"):
        ReferenceDescriptors.load(tmp_path / "r", descriptor_space="rgb")
    with pytest.raises(ReferenceMismatch, match="feature_dim"):
        ReferenceDescriptors.load(tmp_path / "r", feature_dim=1024)
    meta = json.loads((tmp_path / "r" / "references.json").read_text())
    meta["feature_dim"] = 5
    (tmp_path / "r" / "references.json").write_text(json.dumps(meta))
    with pytest.raises(ReferenceMismatch, match="feature_dim"):
        ReferenceDescriptors.load(tmp_path / "r")
    with pytest.raises(FileNotFoundError, match="make-references"):
        ReferenceDescriptors.load(tmp_path / "missing")
    with pytest.raises(ValueError, match="names"):
        ReferenceDescriptors(["a"], np.zeros((2, 3)), "rgb")


def test_references_of_the_retired_uncentred_rgb_are_refused(tmp_path) -> None:
    from gendp_server.fields import FieldsConfig, FieldsPipeline

    ReferenceDescriptors(["pencil"], np.full((1, 3), 0.6, np.float32), "rgb").save(tmp_path / "r")
    old = ReferenceDescriptors.load(tmp_path / "r")
    with pytest.raises(ReferenceMismatch, match="retired.*centred"):
        FieldsPipeline(FieldsConfig(), old)


@pytest.fixture(scope="module")
def scene_images(scene, tmp_path_factory):
    d = tmp_path_factory.mktemp("imgs")
    paths, sids = [], []
    for name, K, T in default_cameras(240, 320)[:2]:
        color, _, sid = scene.render(K, T, 240, 320)
        p = d / f"{name}.png"
        iio.imwrite(p, color)
        paths.append(str(p))
        sids.append(sid)
    return paths, sids


def test_make_references_from_json_and_cli_points(scene, scene_images, tmp_path, capsys) -> None:
    paths, sids = scene_images
    picks = {}
    for m, obj in enumerate(scene.objects[:2]):
        per = {}
        for i, sid in enumerate(sids):
            vv, uu = np.nonzero(sid == m + 1)
            sel = np.linspace(0, len(uu) - 1, 5).round().astype(int)
            per[str(i) if i == 0 else paths[i].split("/")[-1]] = [
                [int(uu[j]), int(vv[j])] for j in sel
            ]
        picks[obj.name] = per
    (tmp_path / "picks.json").write_text(json.dumps(picks))
    out = tmp_path / "refs"
    rc = main(
        [
            "make-references",
            "--backbone",
            "rgb",
            "--images",
            *paths,
            "--points",
            str(tmp_path / "picks.json"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    refs = ReferenceDescriptors.load(out, descriptor_space=RGB_DESCRIPTOR_SPACE, feature_dim=3)
    assert refs.names == [o.name for o in scene.objects[:2]]
    for m, obj in enumerate(scene.objects[:2]):  # the rgb descriptor is the centred colour
        np.testing.assert_allclose(refs.descriptors[m], centred(obj.color), atol=0.02)
        assert len(refs.sources[obj.name]) == 2  # averaged over both images
    previews = sorted(out.glob("preview_*.png"))
    assert len(previews) == 2 and iio.imread(previews[0]).ndim == 3
    # the CLI-list form
    vv, uu = np.nonzero(sids[0] == 3)
    rc = main(
        [
            "make-references",
            "--images",
            paths[0],
            "--point",
            f"blue:0:{uu[0]},{vv[0]}",
            "--out",
            str(tmp_path / "r2"),
        ]
    )
    assert rc == 0
    r2 = ReferenceDescriptors.load(tmp_path / "r2")
    np.testing.assert_allclose(r2.descriptors[0], centred(scene.objects[2].color), atol=0.01)
    with pytest.raises(ValueError, match="outside"):
        main(
            [
                "make-references",
                "--images",
                paths[0],
                "--point",
                "x:0:9999,1",
                "--out",
                str(tmp_path / "r3"),
            ]
        )


def test_click_without_display_is_refused(scene_images, tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="display"):
        main(
            [
                "make-references",
                "--images",
                scene_images[0][0],
                "--click",
                "mug",
                "--out",
                str(tmp_path / "r"),
            ]
        )


def _check_pictures(out_dir, stem: str, n_points: int, n_panels: int) -> None:
    import open3d as o3d

    png = out_dir / f"{stem}_fields.png"
    assert png.is_file() and iio.imread(png).shape[0] > 200
    plys = sorted(out_dir.glob(f"{stem}_*.ply"))
    assert len(plys) == n_panels
    pc = o3d.io.read_point_cloud(str(plys[0]))
    assert len(pc.points) == n_points and pc.has_colors()


def test_pictures_from_an_observation_file(scene, tmp_path, capsys) -> None:
    obs = scene.observation(height=240, width=320)
    (tmp_path / "obs.msgpack").write_bytes(encode(obs))
    # references for two of the objects, made through the command
    refs = ReferenceDescriptors(
        ["red", "green"], centred([[220, 30, 30], [30, 200, 40]]), RGB_DESCRIPTOR_SPACE
    )
    refs.save(tmp_path / "refs")
    rc = main(
        [
            "pictures",
            "--obs",
            str(tmp_path / "obs.msgpack"),
            "--references",
            str(tmp_path / "refs"),
            "--num-points",
            "500",
            "--out",
            str(tmp_path / "pics"),
        ]
    )
    assert rc == 0
    _check_pictures(tmp_path / "pics", "obs", 500, 3)  # rgb + 2 channels
    assert "timings ms" in capsys.readouterr().out


def test_pictures_from_an_episode_store_frame(scene, tmp_path) -> None:
    from gendp_protocols.episodes import EpisodeStore

    store = EpisodeStore(tmp_path / "store")
    w = store.begin_episode({"task": "synthetic"})
    for t in range(2):
        w.append(scene.observation(height=120, width=160, seq=t), np.zeros(14, dtype=np.float32))
    w.finish(True)
    rc = main(
        [
            "pictures",
            "--episodes",
            str(tmp_path / "store"),
            "--episode",
            "0",
            "--t",
            "1",
            "--num-points",
            "200",
            "--out",
            str(tmp_path / "pics"),
        ]
    )
    assert rc == 0
    _check_pictures(tmp_path / "pics", "ep0_t1", 200, 1)


def test_pictures_of_the_synthetic_scene(tmp_path) -> None:
    rc = main(["pictures", "--synthetic", "--num-points", "300", "--out", str(tmp_path)])
    assert rc == 0
    _check_pictures(tmp_path, "synthetic", 300, 5)
