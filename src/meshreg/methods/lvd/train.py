"""Training LVD on synthetic Anny data: L1 on clipped steps, Adam, seeded, checkpoint/resume,
progress bar, loss log (JSON) and loss plot (PNG).

Checkpoints are safetensors (model and optimiser tensors) plus a JSON sidecar (step, losses,
random state, configs), so a resumed run continues the same random stream.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from meshreg.methods.lvd.data import BodyPool, HandPool, make_batch
from meshreg.methods.lvd.infer import template_rest
from meshreg.methods.lvd.model import LVD, LvdConfig


@dataclasses.dataclass
class TrainConfig:
    out: str = "runs/lvd"
    steps: int = 20000
    max_minutes: float = 0.0  # stop (and save) after this wall time; 0: no limit
    batch: int = 8
    n_query: int = 1024
    lr: float = 1e-3
    lr_final: float = 1e-4  # cosine decay to this over ``steps``
    seed: int = 0
    pool: int = 256  # posed bodies kept in memory
    refresh_every: int = 4  # steps between swapping one batch of bodies
    ckpt_every: int = 250
    threads: int = 0  # torch threads; 0: torch's default
    model: dict = dataclasses.field(default_factory=dict)  # LvdConfig (or ImageLvdConfig) overrides
    kind: str = "scan"  # "scan": LVD on body scans; "hand": on hand scans (anny-hand); "image": single-image LVD (issue 9)
    init: str = ""  # warm start from these weights (.safetensors); new input channels start at zero
    partial_share: float = 0.3  # scan kind: share of single-view (partial) training scans

    @classmethod
    def from_file(cls, path) -> "TrainConfig":
        from meshreg.io_utils import load_config

        return load_config(cls, path)


def _lr(cfg: TrainConfig, step: int) -> float:
    t = min(step / max(cfg.steps, 1), 1.0)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + np.cos(np.pi * t))


def _optimizer_tensors(opt: torch.optim.Adam, model: torch.nn.Module) -> dict:
    out = {}
    for name, p in model.named_parameters():
        st = opt.state.get(p)
        if st:
            out[f"opt.{name}.exp_avg"] = st["exp_avg"]
            out[f"opt.{name}.exp_avg_sq"] = st["exp_avg_sq"]
            out[f"opt.{name}.step"] = torch.as_tensor(st["step"], dtype=torch.float64).reshape(1)
    return out


def _load_optimizer(opt, model, tensors):
    for name, p in model.named_parameters():
        if f"opt.{name}.exp_avg" in tensors:
            opt.state[p] = {"exp_avg": tensors[f"opt.{name}.exp_avg"].clone(), "exp_avg_sq": tensors[f"opt.{name}.exp_avg_sq"].clone(),
                            "step": torch.tensor(float(tensors[f"opt.{name}.step"][0]))}


def save_checkpoint(path: Path, model, opt, meta: dict):
    from safetensors.torch import save_file

    from meshreg.io_utils import atomic_path, save_json

    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    tensors.update(_optimizer_tensors(opt, model))
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp))
    save_json(path.with_suffix(".json"), meta)


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Train (or resume) into ``cfg.out``; returns the final meta dict (losses, timings)."""
    from meshreg import body

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    if cfg.kind == "image":
        from meshreg.methods.lvd.image import ImageLVD, ImageLvdConfig, make_image_batch

        mcfg, batch_fn = ImageLvdConfig(**cfg.model), make_image_batch
        model = ImageLVD(body.rest_vertices(), mcfg)
    else:
        mcfg, batch_fn = LvdConfig(**cfg.model), make_batch
        model = LVD(template_rest(cfg.kind), mcfg)
    if cfg.init:
        warm_start(model, cfg.init)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    ckpt = out / "checkpoint.safetensors"
    meta = {"step": 0, "losses": [], "seconds": 0.0, "train_config": dataclasses.asdict(cfg), "model_config": mcfg.as_dict()}
    if resume and ckpt.exists():
        from safetensors.torch import load_file

        tensors = load_file(str(ckpt))
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        _load_optimizer(opt, model, tensors)
        meta = json.loads(ckpt.with_suffix(".json").read_text())
        meta.setdefault("resumed_at", []).append(meta["step"])
        meta["train_config"] = dataclasses.asdict(cfg)
        rng.bit_generator.state = meta["rng_state"]
        torch.set_rng_state(torch.tensor(meta["torch_rng_state"], dtype=torch.uint8))
    pool = HandPool(cfg.pool, rng) if cfg.kind == "hand" else BodyPool(cfg.pool, rng, partial_share=cfg.partial_share)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=meta["step"], desc="train lvd" + ("" if cfg.kind == "scan" else "-" + cfg.kind), unit="step")
    t_start = time.perf_counter() - meta["seconds"]
    t_session = time.perf_counter()
    window = []

    def checkpoint():
        meta["seconds"] = time.perf_counter() - t_start
        meta["rng_state"] = rng.bit_generator.state
        meta["torch_rng_state"] = torch.get_rng_state().tolist()
        save_checkpoint(ckpt, model, opt, meta)
        plot_losses(meta["losses"], out / "loss.png")

    while meta["step"] < cfg.steps:
        step = meta["step"]
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        grid, q, vid, target = batch_fn(pool, mcfg, rng, cfg.batch, cfg.n_query)
        pred = model.step(model.encoder(grid), q, vid)
        loss = (pred - target).abs().sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        window.append(loss.item())
        meta["step"] = step + 1
        if step % cfg.refresh_every == 0:
            pool.refresh()
        if len(window) == 50 or meta["step"] == cfg.steps:
            meta["losses"].append([meta["step"], float(np.mean(window))])
            window = []
        if bar:
            bar.update(1)
            bar.set_postfix_str(f"L1 {window[-1] if window else loss.item():.4f}")
        over = cfg.max_minutes and (time.perf_counter() - t_session) > 60 * cfg.max_minutes
        if meta["step"] % cfg.ckpt_every == 0 or meta["step"] == cfg.steps or over:
            checkpoint()
        if over:
            break
    if bar:
        bar.close()
    checkpoint()
    return meta


def warm_start(model: torch.nn.Module, path) -> None:
    """Load weights into ``model`` where names match; a tensor that grew along its input-channel axis
    (dim 1, e.g. a shading channel added to the first convolution) keeps the old slice and is zero
    in the new part, so the warm-started model first predicts exactly what the old one did."""
    from meshreg.errors import MeshregError
    from meshreg.weights import load_weights

    old, _ = load_weights(path)
    state = model.state_dict()
    for k, v in old.items():
        if k not in state:
            raise MeshregError(f"{path}: has {k}, which this model does not")
        t = state[k]
        if t.shape == v.shape:
            t.copy_(v)
        elif t.dim() > 1 and t.shape[0] == v.shape[0] and t.shape[2:] == v.shape[2:] and t.shape[1] > v.shape[1]:
            t.zero_()
            t[:, : v.shape[1]] = v
        else:
            raise MeshregError(f"{path}: {k} is {tuple(v.shape)}, this model's {tuple(t.shape)}")
    model.load_state_dict(state)


def plot_losses(losses, path):
    """Training curve [[step, L1], ...] as a PNG."""
    if not losses:
        return
    from meshreg.render import line_plot

    a = np.asarray(losses)
    line_plot(path, {"L1": (a[:, 0], a[:, 1])}, "step", "L1 of clipped steps (normalised)")


def export_weights(checkpoint: str | Path, out: str | Path, card: dict) -> dict:
    """Model tensors of a training checkpoint -> a shipped safetensors file with its model card."""
    from safetensors.torch import load_file

    from meshreg.weights import save_weights

    from meshreg import body
    from meshreg.methods.lvd.infer import reference_prediction

    checkpoint = Path(checkpoint)
    tensors = {k[6:]: v for k, v in load_file(str(checkpoint)).items() if k.startswith("model.")}
    meta = json.loads(checkpoint.with_suffix(".json").read_text())
    if meta["train_config"].get("kind") == "image":
        from meshreg.methods.lvd.image import ImageLVD, ImageLvdConfig
        from meshreg.methods.lvd.image import reference_prediction as image_reference

        model = ImageLVD(body.rest_vertices(), ImageLvdConfig(**meta["model_config"]))
        model.load_state_dict(tensors)
        check = {"what": "methods.lvd.image.reference_prediction(model, 16)", "values": image_reference(model.eval()).round(6).tolist()}
    else:
        kind = meta["train_config"].get("kind", "scan")
        model = LVD(template_rest(kind), LvdConfig(**meta["model_config"]))
        model.load_state_dict(tensors)
        rest = template_rest(kind) if kind == "hand" else None
        check = {"what": "reference_prediction(model, 16" + (", the anny-hand template's rest)" if rest is not None else ")"),
                 "values": reference_prediction(model.eval(), 16, rest).round(6).tolist()}
    card = {**card, "check": check}
    card = {"model_config": meta["model_config"], "train_config": meta["train_config"], "steps": meta["step"],
            "train_seconds": round(meta["seconds"], 1), "final_loss": meta["losses"][-1][1] if meta["losses"] else None, **card}
    return save_weights(out, tensors, card)
