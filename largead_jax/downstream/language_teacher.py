"""Language-aligned 2D teachers of zero-shot segmentation: per-point image features in a joint
image-text space, and the text embeddings of the class prompts in the same space.

`ClipTeacher`: a local CLIP ViT checkpoint (models/clip.py), dense MaskCLIP features sampled
bilinearly at each point's pixel, CLIP's text tower over the prompts.

`SimulatedClip`: the stand-in on the embedded scenes, where no CLIP weights can be had. It
is a simulation, and says so (`simulated` in eval.json). Rules, fixed before the first run:
- the "text" embedding of a class name is a unit Gaussian vector in SIM_DIM dimensions seeded
  by the name's SHA-256 (so it is the same in every run and for every class order);
- each pixel's feature starts as its rendered class's embedding; per image and class, a share
  alpha ~ U(0, SIM_CONFUSE_MAX) of that class's pixels' feature is moved to its confusable
  class's embedding (CONFUSABLE: road and sidewalk, car and truck, ...), so the confusable
  class wins for a class region whenever alpha > 1/2 (one region in six at 0.6);
- the map is blurred by a Gaussian of SIM_BLUR_PX pixels (CLIP's dense features come from
  16-pixel patches: class boundaries bleed), sky pixels contributing nothing;
- i.i.d. Gaussian noise of SIM_NOISE per channel is added, and every feature scaled to unit length.
Draws are seeded per (frame, camera), so a frame's features are reproducible.

Both give `point_features(frame) -> (features (N, D) float32 unit, seen (N,) bool)`: the mean
over the cameras that see a point (OpenScene's multi-view fusion), zero where none does.
"""
from __future__ import annotations

import hashlib

import cv2
import numpy as np

from ..data.frame import Frame
from ..data.projection import project_frame

RULES_VERSION = 1
SIM_DIM = 64
SIM_CONFUSE_MAX = 0.6
SIM_BLUR_PX = 3.0
SIM_NOISE = 0.2
# class name -> its confusable class (the embedded scenes' names: data/synthetic/classes.py)
CONFUSABLE = {"road": "sidewalk", "sidewalk": "road", "terrain": "vegetation", "vegetation": "terrain",
              "building": "vegetation", "pole": "traffic_sign", "traffic_sign": "pole", "car": "truck",
              "truck": "car", "pedestrian": "cyclist", "cyclist": "pedestrian"}


def _unit(x, axis=-1):
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return np.where(n > 0, x / np.maximum(n, 1e-12), 0.0).astype(np.float32)


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256("/".join(map(str, parts)).encode()).digest()[:8], "little")


def prompts(class_names, template: str) -> list[str]:
    """OpenScene's prompt per class name ("a {} in a scene"), underscores read as spaces."""
    if "{}" not in template:
        raise ValueError(f"zeroshot.prompt {template!r} has no {{}} for the class name")
    return [template.format(n.replace("_", " ")) for n in class_names]


def fuse_views(n: int, dim: int, views) -> tuple[np.ndarray, np.ndarray]:
    """views: (point indices, (P, D) features) per camera -> (unit mean per point, seen)."""
    acc, cnt = np.zeros((n, dim), np.float64), np.zeros(n, np.int64)
    for idx, f in views:
        np.add.at(acc, idx, f)
        np.add.at(cnt, idx, 1)
    return _unit(acc), cnt > 0


class SimulatedClip:
    simulated = True
    dim = SIM_DIM

    def __init__(self, class_names):
        self.class_names = tuple(class_names)  # the label space of the renders' semantic buffers

    @staticmethod
    def embed(name: str) -> np.ndarray:
        return _unit(np.random.default_rng(_seed("simulated-clip-text", name)).normal(size=SIM_DIM))

    def text_embeddings(self, names, template: str = "") -> np.ndarray:
        """(len(names), D): keyed by the class name alone (the simulation has no prompt to read)."""
        return np.stack([self.embed(n) for n in names])

    def pixel_features(self, cam, seed_key: str) -> np.ndarray:
        """(H, W, D) unit features of one rendered camera image."""
        if cam.semantic is None:
            raise ValueError(f"camera {cam.name}: the simulated language teacher needs the renderer's semantic buffer "
                             "(embedded scenes only); on real data set zeroshot.teacher='clip' and zeroshot.clip_weights")
        rng = np.random.default_rng(_seed(RULES_VERSION, seed_key, cam.name))
        vec = np.zeros((len(self.class_names), SIM_DIM), np.float32)  # per class: its mixed embedding
        for c, name in enumerate(self.class_names):
            if c == 0:
                continue  # ignore class: no pixel of the renders has it
            alpha = rng.uniform(0.0, SIM_CONFUSE_MAX)
            other = CONFUSABLE.get(name)
            vec[c] = (1 - alpha) * self.embed(name) + (alpha * self.embed(other) if other else 0.0)
        sem = cam.semantic
        onehot = np.zeros(sem.shape + (len(self.class_names),), np.float32)
        valid = sem >= 0
        onehot[valid, np.clip(sem[valid], 0, len(self.class_names) - 1)] = 1.0
        soft = cv2.GaussianBlur(onehot, (0, 0), SIM_BLUR_PX, borderType=cv2.BORDER_REPLICATE)
        soft = soft.reshape(sem.shape + (-1,))  # cv2 drops a trailing axis of one channel
        feats = soft @ vec + rng.normal(0.0, SIM_NOISE, sem.shape + (SIM_DIM,)).astype(np.float32)
        return _unit(feats)

    def point_features(self, frame: Frame):
        views = []
        for cam, pr in zip(frame.cameras, project_frame(frame)):
            f = self.pixel_features(cam, frame.item)
            views.append((pr.point_idx, f[pr.pixels[:, 0], pr.pixels[:, 1]]))
        return fuse_views(frame.num_points, SIM_DIM, views)


class ClipTeacher:
    simulated = False

    def __init__(self, weights: str, activation: str, bpe_vocab: str = ""):
        import jax

        from ..models.clip import load_clip
        from ..models.clip_tokenizer import ClipTokenizer

        self.clip = load_clip(weights, activation)
        self.tokenizer = ClipTokenizer(bpe_vocab or None, self.clip.text.arch.context)
        self.dim = self.clip.embed
        self._dense = jax.jit(lambda v, x: self.clip.visual.apply(v, x))
        self._text = jax.jit(lambda v, t: self.clip.text.apply(v, t))

    def text_embeddings(self, names, template: str) -> np.ndarray:
        """(len(names), D) unit CLIP embeddings of the prompts `template.format(name)`."""
        return _unit(np.asarray(self._text(self.clip.text_vars, self.tokenizer(prompts(names, template)))))

    def dense(self, image: np.ndarray) -> tuple[np.ndarray, float, float]:
        """(rows, cols, D) features of an image resized to multiples of the patch, and the
        scale factors (x, y) from the image's pixels to the resized one's."""
        p = self.clip.stride
        h, w = image.shape[:2]
        H, W = max(p, int(round(h / p)) * p), max(p, int(round(w / p)) * p)
        img = cv2.resize(image, (W, H), interpolation=cv2.INTER_LINEAR) if (H, W) != (h, w) else image
        return np.asarray(self._dense(self.clip.visual_vars, img[None]))[0], W / w, H / h

    def point_features(self, frame: Frame):
        p = self.clip.stride
        views = []
        for cam, pr in zip(frame.cameras, project_frame(frame)):
            fmap, sx, sy = self.dense(cam.image)
            # token (i, j) covers pixels [p*j, p*(j+1)): its centre sits at p*j + (p-1)/2
            gx = ((pr.uv[:, 0] + 0.5) * sx - 0.5 - (p - 1) / 2) / p
            gy = ((pr.uv[:, 1] + 0.5) * sy - 0.5 - (p - 1) / 2) / p
            views.append((pr.point_idx, bilinear(fmap, gy, gx)))
        return fuse_views(frame.num_points, self.dim, views)


def bilinear(fmap: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """fmap (R, C, D) sampled at fractional (y, x) cell coordinates, clamped at the borders."""
    R, C = fmap.shape[:2]
    y, x = np.clip(y, 0, R - 1), np.clip(x, 0, C - 1)
    y0, x0 = np.floor(y).astype(int), np.floor(x).astype(int)
    y1, x1 = np.minimum(y0 + 1, R - 1), np.minimum(x0 + 1, C - 1)
    wy, wx = (y - y0)[:, None], (x - x0)[:, None]
    return ((1 - wy) * ((1 - wx) * fmap[y0, x0] + wx * fmap[y0, x1]) + wy * ((1 - wx) * fmap[y1, x0] + wx * fmap[y1, x1]))


def build_language_teacher(zc, class_names):
    """The teacher named by config.zeroshot (`zc`)."""
    if zc.teacher == "simulated":
        return SimulatedClip(class_names)
    if zc.teacher == "clip":
        return ClipTeacher(zc.clip_weights, zc.clip_activation, zc.bpe_vocab)
    raise ValueError(f"zeroshot.teacher {zc.teacher!r}: choose 'simulated' (embedded scenes) or 'clip'")
