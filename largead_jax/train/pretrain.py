"""Image-to-LiDAR pretraining: the jit train step, the loop, checkpoints, metrics (Eq. 12).

`pretrain(config, workdir)` trains from the prepared data under WORKDIR/data, writes
WORKDIR/checkpoints (orbax) and WORKDIR/metrics.jsonl, and resumes from the latest checkpoint
when one exists.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from .. import losses
from ..data.prepare import dataset_dir
from ..models.pretrain_model import Pretrainer
from ..models.teachers import build_teacher
from .checkpoint import Checkpointer
from .loader import PretrainLoader

log = logging.getLogger(__name__)
logging.getLogger("absl").setLevel(logging.WARNING)  # orbax logs every file it writes at INFO


def make_optimizer(pc):
    sched = optax.cosine_onecycle_schedule(transition_steps=max(int(pc.steps), 1), peak_value=float(pc.lr),
                                           pct_start=float(pc.warmup_frac), div_factor=25.0, final_div_factor=1e3)
    return optax.chain(optax.clip_by_global_norm(float(pc.clip_norm)),
                       optax.adamw(sched, weight_decay=float(pc.weight_decay))), sched


def device_batch(batch: dict) -> dict:
    """The arrays the jit step reads (host-only entries start with '_')."""
    return {k: v for k, v in batch.items() if not k.startswith("_")}


def loss_terms(point_emb, pixel_emb, batch, config, num_segments):
    """Every enabled loss term, unweighted: the wiring of features to losses lives here only."""
    lc, tau = config.loss, float(config.pretrain.temperature)
    d = pixel_emb.shape[-1]
    terms = {}
    if lc.vfm.enabled:  # L_vfm / L_slic depending on the superpixel kind
        terms["vfm"] = losses.superpixel_loss(point_emb, batch["point_sp"], pixel_emb.reshape(-1, d),
                                              batch["pixel_sp"].reshape(-1), num_segments, tau)
    return terms


class Pretraining:
    """Model, teacher, optimizer and the jitted step for one config."""

    def __init__(self, config):
        self.config = config
        mc, tc, pc = config.model, config.teacher, config.pretrain
        self.model = Pretrainer(mc.arch, float(mc.width), int(mc.embed_dim))
        self.teacher, self.teacher_vars, _, self.teacher_stride = build_teacher(tc.name, tc.weights, tc.get("endpoint"),
                                                                              seed=int(config.seed))
        self.tx, self.schedule = make_optimizer(pc)
        self.image_hw = tuple(pc.image_hw)
        self.num_segments = int(pc.batch_size) * int(pc.cameras_per_scan) * int(pc.max_superpixels_per_image)
        self.step_fn = jax.jit(self._step, donate_argnums=0)

    def teacher_features(self, teacher_vars, images):
        return jax.lax.stop_gradient(self.teacher.apply(teacher_vars, images))

    def init_state(self, batch):
        b = device_batch(batch)

        def init(b, tv):
            feats = self.teacher_features(tv, b["images"])
            v = self.model.init(jax.random.key(int(self.config.seed)), b["point_feats"], b, feats, self.image_hw,
                                train=True)
            return {"params": v["params"], "batch_stats": v["batch_stats"], "opt_state": self.tx.init(v["params"]),
                    "step": jnp.zeros((), jnp.int32)}

        return jax.jit(init)(b, self.teacher_vars)

    def _step(self, state, b, teacher_vars):
        feats = self.teacher_features(teacher_vars, b["images"])
        weights = {k: float(v.weight) for k, v in self.config.loss.items()}

        def loss_fn(params):
            (pe, ie), upd = self.model.apply({"params": params, "batch_stats": state["batch_stats"]}, b["point_feats"], b,
                                             feats, self.image_hw, train=True, mutable=["batch_stats"])
            terms = loss_terms(pe, ie, b, self.config, self.num_segments)
            total = sum(weights[k] * v for k, v in terms.items())
            return total, (terms, upd["batch_stats"])

        (total, (terms, stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        updates, opt_state = self.tx.update(grads, state["opt_state"], state["params"])
        new = {"params": optax.apply_updates(state["params"], updates), "batch_stats": stats, "opt_state": opt_state,
               "step": state["step"] + 1}
        metrics = {"loss": total, "grad_norm": optax.tree.norm(grads), "lr": self.schedule(state["step"])}
        metrics.update({f"loss_{k}": v for k, v in terms.items()})
        return new, metrics


def _trim_metrics(path: Path, last_step: int):
    """On resume, drop metric lines past the restored step (they will be logged again)."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= last_step]
    path.write_text("".join(ln + "\n" for ln in keep))


def pretrain(config, workdir, progress: bool = True, stop_after: int | None = None):
    """Train config.pretrain.steps steps (resuming); returns (state, last metrics).

    stop_after: stop (as if killed) after that many steps of this call — for resume tests.
    """
    workdir = Path(workdir)
    pc = config.pretrain
    loader = PretrainLoader(config, dataset_dir(config, workdir))
    run = Pretraining(config)
    first = loader.batch(0)
    state = run.init_state(first)
    metrics_path = workdir / "metrics.jsonl"
    start = 0
    with Checkpointer(workdir / "checkpoints", pc.checkpoint_every, pc.keep_checkpoints) as ckpt:
        if ckpt.latest_step() is not None:
            state, meta = ckpt.restore(state)
            start = int(meta["step"])
            if int(meta["seed"]) != int(config.seed):
                raise ValueError(f"checkpoint in {workdir} was made with seed {meta['seed']}, config has {config.seed}")
            log.info("resuming from step %d", start)
            _trim_metrics(metrics_path, start)
        elif metrics_path.exists():
            metrics_path.unlink()
        total = int(pc.steps)
        end = total if stop_after is None else min(total, start + int(stop_after))
        last = {}
        bar = tqdm(total=total, initial=start, desc="pretrain", disable=not progress, unit="step")
        t_prev = time.perf_counter()
        wait = 0.0
        with open(metrics_path, "a") as mf:
            it = loader.prefetch(start, end, int(pc.prefetch))
            while True:
                t_w = time.perf_counter()
                try:
                    step, batch = next(it)
                except StopIteration:
                    break
                wait += time.perf_counter() - t_w
                state, m = run.step_fn(state, device_batch(batch), run.teacher_vars)
                done = step + 1
                if done % int(pc.log_every) == 0 or done == end:
                    m = {k: float(v) for k, v in jax.device_get(m).items()}
                    now = time.perf_counter()
                    n_steps = done - (last.get("step", start))
                    rec = {"step": done, **m, "steps_per_s": n_steps / (now - t_prev),
                           "scans_per_s": n_steps * int(pc.batch_size) / (now - t_prev),
                           "loader_wait_s": wait / max(n_steps, 1), **{k: v for k, v in batch["_stats"].items()
                                                                         if k != "sources"}}
                    mf.write(json.dumps(rec) + "\n")
                    mf.flush()
                    t_prev, wait, last = now, 0.0, rec
                    bar.set_postfix(loss=f"{m['loss']:.3f}", scans_s=f"{rec['scans_per_s']:.2f}")
                bar.update()
                if done % int(pc.checkpoint_every) == 0 or done == total:
                    ckpt.save(done, state, {"step": done, "seed": int(config.seed)}, force=True)
        bar.close()
    return state, last


def load_backbone(workdir, config):
    """(params, batch_stats) of the pretrained backbone from WORKDIR/checkpoints (latest)."""
    loader = PretrainLoader(config, dataset_dir(config, workdir))
    run = Pretraining(config)
    state = run.init_state(loader.batch(0))
    with Checkpointer(Path(workdir) / "checkpoints", 1, 10) as ckpt:
        if ckpt.latest_step() is None:
            raise FileNotFoundError(f"{workdir}/checkpoints: no checkpoint")
        state, _ = ckpt.restore(state)
    return state["params"]["backbone"], state["batch_stats"]["backbone"]


__all__ = ["pretrain", "Pretraining", "loss_terms", "load_backbone", "np"]
