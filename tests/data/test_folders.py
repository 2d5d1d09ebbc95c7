"""ImageSequences: layouts, sampling, preprocessing, ground truth, bad input, collate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from primeify.data import ImageSequences, center_crop, collate, resize


def _write(folder: Path, names: list[str], size: tuple[int, int] = (12, 16), seed: int = 0) -> list[np.ndarray]:
    """Random RGB images (h, w) = ``size`` written with Pillow; their pixels as (h, w, 3) uint8."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    arrays = []
    for name in names:
        array = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        Image.fromarray(array).save(folder / name)
        arrays.append(array)
    return arrays


def _frames(n: int, ext: str = "png") -> list[str]:
    return [f"f{i}.{ext}" for i in range(1, n + 1)]


def test_single_scene_natural_order_and_pixels(tmp_path):
    arrays = _write(tmp_path / "scene", _frames(10))
    data = ImageSequences(tmp_path / "scene", views=3)
    assert len(data) == 3  # 10 frames -> 3 windows, the tail dropped
    x = data[0]
    assert x["scene_id"] == "scene"
    assert [Path(p).name for p in x["paths"]] == ["f1.png", "f2.png", "f3.png"]  # not f1, f10, f2
    assert [Path(p).name for p in data[2]["paths"]] == ["f7.png", "f8.png", "f9.png"]
    assert x["images"].shape == (3, 3, 12, 16) and x["images"].dtype == torch.float32
    expected = torch.from_numpy(np.stack(arrays[:3])).permute(0, 3, 1, 2).float() / 255
    torch.testing.assert_close(x["images"], expected, atol=0, rtol=0)
    assert x["frame_indices"].tolist() == [0, 1, 2] and x["sizes"].tolist() == [[12, 16]] * 3
    assert "depth" not in x and "intrinsics" not in x


def test_multi_scene_layout(tmp_path):
    _write(tmp_path / "b", _frames(6))
    _write(tmp_path / "a", _frames(4, "jpg"))
    (tmp_path / "notes").mkdir()  # no images: not a scene
    data = ImageSequences(tmp_path, views=2)
    assert [s.name for s in data.scenes] == ["a", "b"]
    assert [data[i]["scene_id"] for i in range(len(data))] == ["a", "a", "b", "b", "b"]


def test_stride_sampling(tmp_path):
    _write(tmp_path, _frames(9))
    data = ImageSequences(tmp_path, views=2, stride=3)  # frames 0, 3, 6 -> one window
    assert [s[1] for s in data.samples] == [[0, 3]]
    data = ImageSequences(tmp_path, views=2, stride=1, samples_per_scene=2)
    assert [s[1] for s in data.samples] == [[0, 1], [2, 3]]


def test_random_sampling_is_seeded(tmp_path):
    _write(tmp_path, _frames(20))
    a = ImageSequences(tmp_path, views=4, sampling="random", seed=3, samples_per_scene=6)
    b = ImageSequences(tmp_path, views=4, sampling="random", seed=3, samples_per_scene=6)
    c = ImageSequences(tmp_path, views=4, sampling="random", seed=4, samples_per_scene=6)
    assert a.samples == b.samples and a.samples != c.samples
    for _, idx in a.samples:
        assert idx == sorted(set(idx)) and len(idx) == 4 and 0 <= idx[0] and idx[-1] < 20
    assert len(ImageSequences(tmp_path, views=4, sampling="random")) == 5  # default: frames // views
    assert torch.equal(a[1]["frame_indices"], torch.tensor(a.samples[1][1]))


def test_preprocess_gets_the_stack(tmp_path):
    _write(tmp_path, _frames(4))
    seen = []

    def preprocess(images):
        seen.append(images.shape)
        return resize(images, (8, 10))

    x = ImageSequences(tmp_path, views=4, preprocess=preprocess)[0]
    assert seen == [(4, 3, 12, 16)] and x["images"].shape == (4, 3, 8, 10)
    assert x["sizes"].tolist() == [[12, 16]] * 4


def test_frames_of_different_sizes(tmp_path):
    _write(tmp_path, ["a.png"], size=(12, 16))
    _write(tmp_path, ["b.png"], size=(20, 24), seed=1)
    with pytest.warns(UserWarning, match="its frames have 2 sizes"):
        x = ImageSequences(tmp_path, views=2)[0]
    assert x["images"].shape == (2, 3, 12, 16) and x["sizes"].tolist() == [[12, 16], [20, 24]]
    with pytest.warns(UserWarning, match="its frames have 2 sizes"):
        x = ImageSequences(tmp_path, views=2, preprocess=lambda im: center_crop(im, (10, 10)))[0]
    assert x["images"].shape == (2, 3, 10, 10)


def test_transparency_is_composited_on_white(tmp_path):
    rgba = np.zeros((4, 4, 4), dtype=np.uint8)
    rgba[:2] = (255, 0, 0, 255)  # opaque red on top, fully transparent below
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    Image.fromarray(rgba, "RGBA").save(tmp_path / "b.png")
    image = ImageSequences(tmp_path, views=2)[0]["images"][0]
    assert torch.equal(image[:, :2], torch.tensor([1.0, 0.0, 0.0])[:, None, None].expand(3, 2, 4))
    assert torch.equal(image[:, 2:], torch.ones(3, 2, 4))


def _ground_truth(folder: Path, names: list[str], size: tuple[int, int] = (12, 16)) -> dict:
    cameras = {n: {"intrinsics": [[10.0, 0, 8], [0, 10.0, 6], [0, 0, 1]],
                   "extrinsics": [[1, 0, 0, i], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]} for i, n in enumerate(names)}
    (folder / "cameras.json").write_text(json.dumps(cameras))
    (folder / "depth").mkdir()
    for i, name in enumerate(names):
        depth = np.full(size, 1.0 + i, dtype=np.float32)
        depth[0, 0], depth[0, 1] = 0.0, np.nan  # both invalid
        np.save(folder / "depth" / f"{Path(name).stem}.npy", depth)
    return cameras


def test_ground_truth_is_loaded(tmp_path):
    names = _frames(4)
    _write(tmp_path, names)
    _ground_truth(tmp_path, names)
    x = ImageSequences(tmp_path, views=2, preprocess=lambda im: resize(im, (6, 8)))[1]
    assert x["images"].shape == (2, 3, 6, 8)
    assert x["intrinsics"].shape == (2, 3, 3) and x["extrinsics"].shape == (2, 3, 4)
    assert x["extrinsics"][:, 0, 3].tolist() == [2.0, 3.0]  # f3, f4
    assert x["depth"].shape == (2, 12, 16)  # as stored, not preprocessed
    assert not x["valid"][:, 0, :2].any() and x["valid"][:, 1:].all()
    assert (x["depth"][:, 0, :2] == 0).all() and (x["depth"][1, 5] == 4.0).all()


def test_incomplete_ground_truth_is_an_error(tmp_path):
    names = _frames(3)
    _write(tmp_path, names)
    cameras = _ground_truth(tmp_path, names)
    (tmp_path / "depth" / "f2.npy").unlink()
    with pytest.raises(FileNotFoundError, match="f2.npy"):
        ImageSequences(tmp_path, views=2)
    np.save(tmp_path / "depth" / "f2.npy", np.ones((5, 5), dtype=np.float32))
    with pytest.raises(ValueError, match=r"f2.npy is \(5, 5\)"):
        ImageSequences(tmp_path, views=2)[0]
    del cameras["f3.png"]
    (tmp_path / "cameras.json").write_text(json.dumps(cameras))
    with pytest.raises(ValueError, match="no entry for image 'f3.png'"):
        ImageSequences(tmp_path, views=2)


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nowhere does not exist.*\.png"):
        ImageSequences(tmp_path / "nowhere", views=2)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty holds no images.*\.jpg"):
        ImageSequences(tmp_path / "empty", views=2)


def test_too_few_images(tmp_path):
    _write(tmp_path / "short", _frames(2))
    with pytest.raises(ValueError, match="'short': 2 readable frame"):
        ImageSequences(tmp_path / "short", views=3)
    with pytest.raises(ValueError, match="with stride 2"):
        ImageSequences(tmp_path / "short", views=2, stride=2)  # frames 0 only
    _write(tmp_path / "long", _frames(3))
    with pytest.warns(UserWarning, match="skipping scene 'short'"):
        data = ImageSequences(tmp_path, views=3)
    assert data.skipped_scenes == ["short"] and len(data) == 1


def test_corrupt_image_is_skipped_and_counted(tmp_path):
    _write(tmp_path, _frames(4))
    (tmp_path / "f2.png").write_bytes(b"not an image at all")
    with pytest.warns(UserWarning, match="f2.png"):
        data = ImageSequences(tmp_path, views=3)
    assert data.skipped == [str(tmp_path / "f2.png")]
    assert [Path(p).name for p in data[0]["paths"]] == ["f1.png", "f3.png", "f4.png"]


def test_image_that_fails_only_when_decoded_is_replaced(tmp_path):
    _write(tmp_path, _frames(5, "jpg"), size=(64, 64))
    data = ImageSequences(tmp_path, views=2)
    path = tmp_path / "f2.jpg"
    path.write_bytes(path.read_bytes()[:300])  # a truncated JPEG passes Pillow's verify()
    with pytest.warns(UserWarning, match="f2.jpg"):
        x = data[0]
    assert x["frame_indices"].tolist() == [0, 2] and data.skipped == [str(path)]


def test_videos(tmp_path):
    (tmp_path / "clip.mp4").write_bytes(b"\x00" * 16)
    with pytest.raises(ValueError, match="ffmpeg -i .*clip.mp4"):
        ImageSequences(tmp_path / "clip.mp4", views=2)
    with pytest.raises(ValueError, match="Extract the frames first"):
        ImageSequences(tmp_path, views=2)  # a folder holding only a video


def test_gif_frames(tmp_path):
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)]
    frames = [Image.new("RGB", (8, 6), c) for c in colours]
    frames[0].save(tmp_path / "clip.gif", save_all=True, append_images=frames[1:], duration=40)
    data = ImageSequences(tmp_path / "clip.gif", views=2)
    x = data[1]
    assert len(data) == 2 and x["scene_id"] == "clip.gif" and x["paths"][0].endswith("clip.gif#2")
    torch.testing.assert_close(x["images"].mean(dim=(2, 3)), torch.tensor(colours[2:]) / 255.0, atol=0.02, rtol=0)
    assert [s.name for s in ImageSequences(tmp_path, views=2).scenes] == ["clip.gif"]  # a gif beside scenes


def test_collate(tmp_path):
    _write(tmp_path / "a", _frames(4))
    _write(tmp_path / "b", _frames(2), size=(10, 10))
    data = ImageSequences(tmp_path, views=2)
    batch = next(iter(DataLoader(data, batch_size=2, collate_fn=collate)))
    assert batch["images"].shape == (2, 2, 3, 12, 16) and batch["scene_id"] == ["a", "a"]
    assert len(batch["paths"]) == 2 and batch["frame_indices"].tolist() == [[0, 1], [2, 3]]
    with pytest.raises(ValueError, match="'images' of shapes"):
        collate([data[0], data[2]])
    with pytest.raises(ValueError, match="differ in keys"):
        collate([data[0], {**data[1], "depth": torch.zeros(2, 12, 16)}])
