"""Image sequences from disk: a folder of frames per scene, optionally with ground truth.

Layouts (``root``):

- a folder holding images: one scene, named after the folder;
- otherwise a folder of scene folders (one level; sub-folders without images are ignored), and
  ``.gif`` files beside them, each gif one scene of its frames;
- a ``.gif`` file: one scene of its frames.

Images are the files ending in ``IMAGE_EXTENSIONS`` (any case), in natural order (``frame2`` before
``frame10``). Each loads with Pillow as RGB; transparent images are composited on white, as VGGT's
loader does (EXIF orientation is not applied, as there). Other videos (``.mp4``, ``.mov``, ...) are not
read: no dependency decodes them; extract their frames first, e.g. ``ffmpeg -i clip.mp4 frames/%05d.jpg``.

Bad input:

- a missing or empty root, or videos only: an error naming the path and what was expected;
- an image of a size the backbone cannot take (``check_size``, e.g. 20 x 2000 pixels, which the
  preprocessing would shrink below one patch): skipped the same way, the warning giving the reason;
- frames of different sizes within a scene: a warning; each is preprocessed, then resized to the
  first frame's size;
- an unreadable image: skipped with a warning, its path appended to ``dataset.skipped`` (images are
  checked when the dataset is built; one that fails only when decoded is replaced in its sample by the
  nearest unused frame; in DataLoader workers that is warned but not recorded in the main process);
- a scene with fewer frames than a sample needs: with other usable scenes it is skipped with a
  warning and its name appended to ``dataset.skipped_scenes``; if no scene is usable, an error naming
  each scene and its count.

Optional ground truth, per scene folder (not for gifs), loaded when present:

- ``cameras.json``: ``{"<image file name>": {"intrinsics": 3x3, "extrinsics": 3x4 or 4x4}, ...}``,
  pinhole intrinsics in pixels of the image file and world-to-camera extrinsics [R | t] with OpenCV
  camera axes (x right, y down, z forward), as in ``primeify.data.synthetic``; every image needs an entry.
- ``depth/<image stem>.npy``: float z-depth (h, w) at the image's size; 0 or non-finite means invalid.
  Every image needs one when the folder exists.

Ground truth is returned as stored, at the files' resolution (``sizes``): ``preprocess`` changes
only ``images``.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch import Tensor
from torch.utils.data import Dataset

from ..errors import DataReadError, InputError, InputNotFoundError
from ..seeds import derive_seed
from .preprocess import resize

__all__ = ["IMAGE_EXTENSIONS", "ImageSequences", "load_image", "collate"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
_GIF = ".gif"
_VIDEOS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
_EXPECTED = (f"a folder of images ({', '.join(IMAGE_EXTENSIONS)}), a folder of such scene folders, "
             f"or a {_GIF} file")


def _video_error(path: Path) -> InputError:
    return InputError(
        f"{path} is a video: primeify reads only image frames and .gif files (none of its dependencies "
        f"decodes {path.suffix}). Extract the frames first, e.g. `ffmpeg -i {path} frames/%05d.jpg`, "
        f"and pass the folder.")


def _natural_key(path: Path) -> list[Any]:
    """Sort key putting ``frame2`` before ``frame10``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name.lower())]


def _listdir(folder: Path, exts: tuple[str, ...]) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts), key=_natural_key)


def _to_rgb(img: Image.Image) -> Image.Image:
    """RGB, with transparency composited on white (as VGGT's loader does for RGBA)."""
    if img.mode in ("RGBA", "LA", "PA") or "transparency" in img.info:
        img = img.convert("RGBA")
        img = Image.alpha_composite(Image.new("RGBA", img.size, (255, 255, 255, 255)), img)
    return img.convert("RGB")


def load_image(path: str | Path, frame: int | None = None) -> Tensor:
    """Image (3, h, w) float32 in [0, 1] from ``path`` (frame ``frame`` of a gif)."""
    with Image.open(path) as img:
        if frame is not None:
            img.seek(frame)
        array = np.asarray(_to_rgb(img), dtype=np.uint8)  # (h, w, 3)
    return torch.from_numpy(array.copy()).permute(2, 0, 1).float() / 255  # (3, h, w)


@dataclass
class _Scene:
    name: str
    frames: list[tuple[Path, int | None]]  # (file, gif frame or None)
    cameras: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
    depth_dir: Path | None = None
    bad: set[int] = field(default_factory=set)  # frames that failed to decode after the check


def _readable(path: Path) -> tuple[int, tuple[int, int]] | None:
    """(number of frames, (height, width)) if Pillow can read ``path`` (1 frame for a still image), else None."""
    try:
        with Image.open(path) as img:
            img.verify()  # must come first: it leaves the file unusable for anything else
        with Image.open(path) as img:
            frames = getattr(img, "n_frames", 1) if path.suffix.lower() == _GIF else 1
            return frames, (img.height, img.width)
    except Exception:  # Pillow raises OSError, SyntaxError, ValueError, struct.error... for broken files
        return None


def _read_cameras(path: Path, names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Intrinsics (3, 3) and extrinsics (3, 4) per image name from a ``cameras.json``."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from exc
    cameras = {}
    for name in names:
        if name not in data:
            raise InputError(f"{path} has no entry for image {name!r}; every image of the scene needs "
                             f'{{"intrinsics": 3x3, "extrinsics": 3x4}}')
        K = np.asarray(data[name].get("intrinsics"), dtype=np.float32)
        E = np.asarray(data[name].get("extrinsics"), dtype=np.float32)
        if K.shape != (3, 3) or E.shape not in ((3, 4), (4, 4)):
            raise InputError(f"{path}[{name!r}]: intrinsics must be 3x3 and extrinsics 3x4 or 4x4, "
                             f"got {K.shape} and {E.shape}")
        cameras[name] = (K, E[:3])
    return cameras


class ImageSequences(Dataset):
    """Samples of ``views`` frames from the scenes under ``root`` (see the module docstring).

    Args:
        root: a folder of images, a folder of scene folders, or a ``.gif``.
        views: frames per sample S.
        sampling: ``"stride"``: every ``stride``-th frame, cut into consecutive windows of ``views``
            (a short tail is dropped); ``"random"``: random subsets of ``views`` frames, in order,
            drawn from a generator seeded with (seed, scene index).
        stride: the step between frames of a window (``"stride"`` only).
        seed: seed (>= 0) of the random subsets.
        preprocess: a callable (S, 3, h, w) -> (S, 3, H, W), e.g. ``adapter.preprocess``; frames of
            different sizes are preprocessed one by one and resized to the first frame's size.
        samples_per_scene: ``"stride"``: at most this many windows per scene (default: all);
            ``"random"``: this many subsets per scene (default: frames // views, at least 1).
        check_size: ``(height, width) -> reason or None``: images with a reason (say, too thin for the
            backbone's preprocessing) are skipped like unreadable ones, before any training.

    Attributes:
        skipped: paths of unreadable (or `check_size`-refused) images that were left out.
        skipped_scenes: names of scenes with too few frames that were left out.
        samples: (scene index, frame indices) of each item.

    Items are dicts: ``images`` (S, 3, H, W), ``scene_id`` (str), ``paths`` (S file paths, a gif frame
    as ``clip.gif#7``), ``frame_indices`` (S,) in the scene, ``sizes`` (S, 2) (h, w) on disk, and when the
    scene has them ``intrinsics`` (S, 3, 3), ``extrinsics`` (S, 3, 4), ``depth`` and ``valid`` (S, h, w).
    """

    def __init__(self, root: str | Path, views: int, sampling: str = "stride", stride: int = 1, seed: int = 0,
                 preprocess: Callable[[Tensor], Tensor] | None = None, samples_per_scene: int | None = None,
                 check_size: Callable[[int, int], str | None] | None = None) -> None:
        if sampling not in ("stride", "random"):
            raise InputError(f"sampling must be 'stride' or 'random', got {sampling!r}")
        if views < 1 or stride < 1 or (samples_per_scene is not None and samples_per_scene < 1):
            raise InputError(f"views, stride and samples_per_scene must be >= 1, "
                             f"got {views}, {stride}, {samples_per_scene}")
        self.root, self.views, self.sampling, self.stride, self.seed = Path(root), views, sampling, stride, seed
        self.preprocess, self.check_size = preprocess, check_size
        self.skipped: list[str] = []
        self.skipped_scenes: list[str] = []
        self.scenes = self._usable(self._discover())
        self.samples = [(i, idx) for i, scene in enumerate(self.scenes)
                        for idx in self._sample(i, len(scene.frames), samples_per_scene)]

    # -- finding the frames ----------------------------------------------------------------------
    def _discover(self) -> list[_Scene]:
        root = self.root
        if not root.exists():
            raise InputNotFoundError(f"{root} does not exist; expected {_EXPECTED}")
        if root.is_file():
            if root.suffix.lower() == _GIF:
                return [self._gif_scene(root, root.name)]
            if root.suffix.lower() in _VIDEOS:
                raise _video_error(root)
            raise InputError(f"{root} is a file; expected {_EXPECTED}")
        if _listdir(root, IMAGE_EXTENSIONS):
            return [self._folder_scene(root, root.name)]
        scenes = []
        for path in sorted(root.iterdir(), key=_natural_key):
            if path.is_dir() and _listdir(path, IMAGE_EXTENSIONS):
                scenes.append(self._folder_scene(path, path.name))
            elif path.is_file() and path.suffix.lower() == _GIF:
                scenes.append(self._gif_scene(path, path.name))
        videos = _listdir(root, _VIDEOS)
        if not scenes and videos:
            raise _video_error(videos[0])
        if not scenes:
            raise InputNotFoundError(f"{root} holds no images, neither directly nor in its sub-folders; "
                                    f"expected {_EXPECTED}")
        if videos:
            warnings.warn(f"ignoring {len(videos)} video file(s) in {root} ({videos[0].name}, ...): extract their "
                          f"frames first, e.g. `ffmpeg -i {videos[0].name} frames/%05d.jpg`", stacklevel=3)
        return scenes

    def _skip(self, path: Path, reason: str = "unreadable") -> None:
        warnings.warn(f"skipping image {path}: {reason}")
        self.skipped.append(str(path))

    def _checked(self, path: Path) -> tuple[int, tuple[int, int]] | None:
        """`_readable`'s answer for an image the backbone can take; skips (with the reason) one it cannot."""
        found = _readable(path)
        if found is None:
            self._skip(path)
            return None
        reason = self.check_size(*found[1]) if self.check_size else None
        if reason:
            self._skip(path, reason)
            return None
        return found

    def _folder_scene(self, folder: Path, name: str) -> _Scene:
        frames: list[tuple[Path, int | None]] = []
        sizes = set()
        for path in _listdir(folder, IMAGE_EXTENSIONS):
            found = self._checked(path)
            if found is not None:
                frames.append((path, None))
                sizes.add(found[1])
        if len(sizes) > 1:
            shown = " and ".join(f"{w}x{h}" for h, w in sorted(sizes)[:2])
            warnings.warn(f"scene {name!r}: its frames have {len(sizes)} sizes ({shown}, ...); each frame is "
                          "preprocessed on its own, then resized to the first frame's size", stacklevel=3)
        scene = _Scene(name, frames)
        if (folder / "cameras.json").is_file():
            scene.cameras = _read_cameras(folder / "cameras.json", [p.name for p, _ in frames])
        if (folder / "depth").is_dir():
            scene.depth_dir = folder / "depth"
            missing = [p.name for p, _ in frames if not (scene.depth_dir / f"{p.stem}.npy").is_file()]
            if missing:
                raise InputNotFoundError(f"{scene.depth_dir} has no depth for {len(missing)} image(s), e.g. "
                                        f"{missing[0]} (expected {Path(missing[0]).stem}.npy)")
        return scene

    def _gif_scene(self, path: Path, name: str) -> _Scene:
        found = self._checked(path)
        return _Scene(name, [(path, k) for k in range(found[0] if found else 0)])

    def _usable(self, scenes: list[_Scene]) -> list[_Scene]:
        """The scenes with enough frames for one sample; warn about the others, or raise if none is."""
        def count(scene: _Scene) -> int:  # frames a sample can draw from
            n = len(scene.frames)
            return -(-n // self.stride) if self.sampling == "stride" else n

        short = [s for s in scenes if count(s) < self.views]
        rule = f" with stride {self.stride}" if self.sampling == "stride" and self.stride > 1 else ""
        if len(short) == len(scenes):
            found = ", ".join(f"{s.name!r}: {len(s.frames)} readable frame(s)" for s in short)
            raise InputError(f"no scene under {self.root} has enough frames for views={self.views}{rule} ({found})")
        for s in short:
            warnings.warn(f"skipping scene {s.name!r}: {len(s.frames)} readable frame(s), "
                          f"too few for views={self.views}{rule}", stacklevel=3)
            self.skipped_scenes.append(s.name)
        return [s for s in scenes if count(s) >= self.views]

    def _sample(self, scene_index: int, n: int, limit: int | None) -> list[list[int]]:
        """Frame indices of each sample of a scene of ``n`` frames."""
        if self.sampling == "stride":
            kept = list(range(0, n, self.stride))
            windows = [kept[i:i + self.views] for i in range(0, len(kept) - self.views + 1, self.views)]
            return windows[:limit]
        g = torch.Generator().manual_seed(derive_seed("folder-frames", seed=self.seed, scene=scene_index))
        count = limit if limit is not None else max(1, n // self.views)
        return [sorted(torch.randperm(n, generator=g)[:self.views].tolist()) for _ in range(count)]

    # -- loading ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.samples)

    def _load_frames(self, scene: _Scene, indices: list[int]) -> tuple[list[int], list[Tensor]]:
        """Decode the frames, replacing one that fails by the nearest frame not in the sample."""
        indices, images = list(indices), []
        for j, i in enumerate(indices):
            while True:
                path, frame = scene.frames[i]
                try:
                    images.append(load_image(path, frame))
                    break
                except Exception:  # as in _readable: a file can pass Pillow's verify() and fail to decode
                    self._skip(path)
                    scene.bad.add(i)
                    spare = [k for k in range(len(scene.frames)) if k not in scene.bad and k not in indices]
                    if not spare:
                        raise DataReadError(f"scene {scene.name!r} has too few decodable frames for views={self.views}")
                    i = indices[j] = min(spare, key=lambda k: abs(k - indices[j]))
        order = sorted(range(len(indices)), key=indices.__getitem__)  # a replacement may break the order
        return [indices[j] for j in order], [images[j] for j in order]

    def _stack(self, images: list[Tensor]) -> Tensor:
        """(S, 3, H, W): preprocessed together when the frames share a size, else one by one."""
        if len({tuple(x.shape) for x in images}) == 1:
            return self.preprocess(torch.stack(images)) if self.preprocess else torch.stack(images)
        frames = [self.preprocess(x[None])[0] if self.preprocess else x for x in images]
        height, width = frames[0].shape[-2:]
        return torch.stack([resize(x, (height, width)) for x in frames])

    def __getitem__(self, index: int) -> dict[str, Any]:
        scene_index, indices = self.samples[index]
        scene = self.scenes[scene_index]
        indices, images = self._load_frames(scene, indices)
        frames = [scene.frames[i] for i in indices]
        out: dict[str, Any] = {
            "images": self._stack(images),
            "scene_id": scene.name,
            "paths": [str(p) if k is None else f"{p}#{k}" for p, k in frames],
            "frame_indices": torch.tensor(indices),
            "sizes": torch.tensor([x.shape[-2:] for x in images]),
        }
        if scene.cameras is not None:
            K, E = zip(*(scene.cameras[p.name] for p, _ in frames))
            out["intrinsics"], out["extrinsics"] = torch.from_numpy(np.stack(K)), torch.from_numpy(np.stack(E))
        if scene.depth_dir is not None:
            depth = []
            for (path, _), image in zip(frames, images):
                file = scene.depth_dir / f"{path.stem}.npy"
                try:
                    d = np.load(file, allow_pickle=False).astype(np.float32)
                except (OSError, ValueError) as exc:  # missing, truncated, pickled or not an array at all
                    raise InputError(f"{file}: not a readable depth map ({exc}); write it with numpy.save") from exc
                if d.shape != tuple(image.shape[-2:]):
                    raise InputError(f"{file} is {d.shape}, but its image {path.name} is {tuple(image.shape[-2:])}")
                depth.append(torch.from_numpy(d))
            if len({d.shape for d in depth}) > 1:
                raise InputError(f"scene {scene.name!r}: frames of different sizes cannot stack their depth maps")
            depth_t = torch.stack(depth)
            out["valid"] = torch.isfinite(depth_t) & (depth_t > 0)
            out["depth"] = torch.where(out["valid"], depth_t, 0.0)
        return out


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch samples for a DataLoader: tensors stacked to (B, S, ...), other values in lists.

    Raises:
        InputError (a ValueError): the samples have different keys (ground truth in some scenes only) or a
            tensor of different shapes (e.g. depth at different resolutions).
    """
    keys = list(samples[0])
    for sample in samples[1:]:
        if set(sample) != set(keys):
            raise InputError(f"samples differ in keys ({sorted(set(keys) ^ set(sample))}): give every scene "
                             f"the same ground truth, or use batch_size=1")
    batch: dict[str, Any] = {}
    for key in keys:
        values = [s[key] for s in samples]
        if isinstance(values[0], Tensor):
            shapes = sorted({tuple(v.shape) for v in values})
            if len(shapes) > 1:
                raise InputError(f"cannot batch {key!r} of shapes {shapes}: use batch_size=1 or a preprocess "
                                 f"that gives every scene one size")
            batch[key] = torch.stack(values)
        else:
            batch[key] = values
    return batch
