"""``rgbd-pose fit``: one command from an object set to a checkpoint that pose_node loads.

Stages, each resumable, in a work folder beside the checkpoint (``CKPT.work`` by default):

1. render: the validation and calibration splits, then training scenes in batches, drawn from
   ``FitConfig.cameras`` in turn (640 x 480 and 1280 x 720 sensors, focal lengths 480-1100 px,
   0.4-1.5 m, structured-light and time-of-flight depth with their holes), appearance-agnostic
   (random flat colours, procedural textures, grey, white) with distractors and touching objects;
2. train: the SegNet and the pose net side by side, each in its own process with half the cores,
   in chunks of ``chunk_steps`` steps saved after each one; from ``init`` (the shipped demo
   checkpoint) every tensor that does not depend on the object set;
3. calibrate: the detection confidence and the covariance on the calibration split;
4. report: end to end (every detection; the publish thresholds chosen on it, ``publish.json``:
   robustness.choose_publish_thresholds; what pose_node publishes at them, with a warning when that is
   little) and true-mask figures on the validation split, ``fit_report.md`` / ``.json``.

The budget (``--hours``) is wall-clock time on this machine, counted over every run, and spread
over the stages by ``FitConfig.shares``. Each trainer stops the last chunk that fits in its share;
each net kept is its best chunk on the validation split (the pose net with true masks, the SegNet
alone: instances found and named). Running the command
again goes on where it stopped; with a larger ``--hours`` the training goes on from its last
chunk (at the full rate again until the last quarter of the new share), and the calibration
and the report are redone for the new weights. Nothing is chosen
on test data: the splits are rendered from seeds of their own.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import yaml

STATE_FILE = "fit_state.json"
REPORT = "fit_report"


@dataclass(frozen=True)
class FitCamera:
    """A family of sensors the training data covers (a SynthConfig subset)."""

    width: int
    height: int
    focal: tuple[float, float]
    weight: float = 1.0  # share of the training scenes


def _synth_fit_yaml() -> dict:
    from .resources import config_file

    return yaml.safe_load(config_file("synth_fit.yaml").read_text())


@dataclass(frozen=True)
class FitConfig:
    shares: dict = field(default_factory=lambda: {"render": 0.12, "train": 0.78, "calibrate": 0.07, "report": 0.03})
    cameras: tuple = (
        FitCamera(640, 480, (480.0, 720.0), 2.0),
        FitCamera(1280, 720, (600.0, 1100.0), 1.0),
    )
    # the SynthConfig fields of every split (model/offline/synth_config.py): config/synth_fit.yaml
    synth: dict = field(default_factory=_synth_fit_yaml)
    images_per_scene: int = 20
    scenes_per_batch: int = 10
    max_train_scenes: int = 400
    val_scenes: int = 8
    calib_scenes: int = 16
    split_images_per_scene: int = 10
    seed: int = 9100  # train scenes; val seed + 1, calib seed + 2
    init: str | None = "demo"  # a checkpoint directory whose shared tensors start both nets; "demo": the shipped one
    pose: dict = field(
        default_factory=lambda: {
            "net": "lite",
            "batch_size": 8,
            "lr": 3e-4,
            "ranking_weight": 1.0,
            "n_model_points": 200,
            "min_visib_fract": 0.2,
        }
    )
    seg: dict = field(
        default_factory=lambda: {
            "net": "lite",
            "batch_size": 4,
            "lr": 6e-4,
            "depth_input": "normals",
            "normal_window": 3,
            "input_focal": 360.0,
        }
    )
    chunk_steps: dict = field(default_factory=lambda: {"seg": 250, "pose": 400})
    lr_drop_at: float = 0.75  # of a trainer's share: from there on its rate is x lr_drop_factor
    lr_drop_factor: float = 0.2


def load_fit_config(path: str | Path | None) -> FitConfig:
    if path is None:
        return FitConfig()
    data = yaml.safe_load(Path(path).read_text()) or {}
    known = {f.name for f in fields(FitConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{path}: unknown fit key(s) {unknown}; known: {sorted(known)}")
    if "cameras" in data:
        data["cameras"] = tuple(FitCamera(**{**c, "focal": tuple(c["focal"])}) for c in data["cameras"])
    for key in ("shares", "synth", "pose", "seg", "chunk_steps"):
        if key in data:
            data[key] = {**getattr(FitConfig(), key), **data[key]}
    cfg = replace(FitConfig(), **data)
    if abs(sum(cfg.shares.values()) - 1.0) > 1e-6 or set(cfg.shares) != {"render", "train", "calibrate", "report"}:
        raise ValueError(f"{path}: shares must give render, train, calibrate and report, summing to 1")
    return cfg


class FitState:
    """The work folder's ``fit_state.json``: what each stage has done and the seconds it spent."""

    def __init__(self, work: Path):
        self.path = work / STATE_FILE
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {"spent_s": {}, "stages": {}}

    def spent(self, stage: str) -> float:
        return float(self.data["spent_s"].get(stage, 0.0))

    def add(self, stage: str, seconds: float) -> None:
        self.data["spent_s"][stage] = self.spent(stage) + seconds
        self.save()

    def stage(self, name: str) -> dict:
        return self.data["stages"].setdefault(name, {})

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1) + "\n")
        tmp.replace(self.path)


def _synth(cfg: FitConfig, camera: FitCamera, split: str):
    from model.offline.synth_config import synth_config

    return synth_config(
        split=split,
        **{**cfg.synth, "width": camera.width, "height": camera.height, "focal": list(camera.focal)},
    )


def _camera_of_batch(cfg: FitConfig, batch: int) -> FitCamera:
    """The camera family of training batch ``batch``: the cameras in turn, by their weights."""
    weights = [c.weight for c in cfg.cameras]
    cycle = []
    for i, w in enumerate(weights):
        cycle += [i] * max(1, round(w / min(weights)))
    return cfg.cameras[cycle[batch % len(cycle)]]


def _say(msg: str) -> None:
    print(f"fit: {msg}", flush=True)


def render_stage(cfg, objects_yaml, data: Path, state: FitState, budget_s: float, workers) -> None:
    """The validation split (the first camera family) and the calibration split (half from each of the first
    two), each from its own seed, then training batches until the render share or ``max_train_scenes``."""
    from model.offline.synth import generate

    st = state.stage("render")
    small = [("val", cfg.val_scenes, cfg.seed + 1, cfg.cameras[0]), ("calib", cfg.calib_scenes, cfg.seed + 2, None)]
    for split, scenes, seed, camera in small:
        if st.get(split):
            continue
        t0 = time.perf_counter()
        # calib: half its scenes from each of the first two camera families, as two scene ranges of one split
        parts = (
            [(camera, 0, scenes)]
            if camera
            else [(c, k * (scenes // 2), scenes // 2) for k, c in enumerate(cfg.cameras[:2])]
        )
        for cam, first, n in parts:
            generate(
                objects_yaml,
                data,
                n,
                cfg.split_images_per_scene,
                seed,
                workers,
                _synth(cfg, cam, split),
                progress=False,
                first_scene=first,
            )
        st[split] = True
        state.add("render", time.perf_counter() - t0)
        _say(f"rendered {split} ({scenes} x {cfg.split_images_per_scene}) in {time.perf_counter() - t0:.0f} s")
    done = int(st.get("train_scenes", 0))
    while done < cfg.max_train_scenes:
        batch = done // cfg.scenes_per_batch
        per_scene = st.get("seconds_per_scene")
        if done and per_scene and state.spent("render") + per_scene * cfg.scenes_per_batch > budget_s:
            break
        n = min(cfg.scenes_per_batch, cfg.max_train_scenes - done)
        t0 = time.perf_counter()
        generate(
            objects_yaml,
            data,
            n,
            cfg.images_per_scene,
            cfg.seed,
            workers,
            _synth(cfg, _camera_of_batch(cfg, batch), "train"),
            progress=False,
            first_scene=done,
        )
        dt = time.perf_counter() - t0
        done += n
        st["train_scenes"] = done
        st["seconds_per_scene"] = dt / n
        state.add("render", dt)
        _say(
            f"rendered training scenes {done}/{cfg.max_train_scenes} ({dt:.0f} s; "
            f"render {state.spent('render'):.0f} of {budget_s:.0f} s)"
        )
    state.save()


def _keep_best(prog: dict, value: float, out: Path, weights: str) -> None:
    """After a chunk: its weights become ``best_<weights>`` when its validation figure is the best so far."""
    if value > prog.get("best", -1):
        prog["best"], prog["best_chunk"] = value, prog["chunks"] + 1
        shutil.copy(out / weights, out / f"best_{weights}")


def _trainer(kind: str, args: dict) -> None:
    """One trainer's loop in its own process: chunk after chunk until its share is spent; after each, the
    chunk is scored on the validation split (the SegNet alone, the pose net with true masks) and the best
    chunk's weights are kept beside the last."""
    import torch

    from model.inference.checkpoint import load_seg_checkpoint
    from model.inference.objects import load_object_set
    from model.offline.mask_quality import segmentation_scores
    from model.offline.train import TrainPoseConfig, TrainSegConfig, load_config, train_pose, train_seg

    torch.set_num_threads(args["threads"])
    obj_ids = [o.obj_id for o in load_object_set(args["objects"])] if kind == "seg" else []
    out = Path(args["out"])
    progress_file = out / "fit_progress.json"
    prog = json.loads(progress_file.read_text()) if progress_file.exists() else {"spent_s": 0.0, "chunks": 0}
    budget, steps = args["budget_s"], args["chunk_steps"]
    while True:
        last = prog.get("last_chunk_s")
        if last and prog["spent_s"] + last > budget:
            break
        if prog["spent_s"] >= budget:
            break
        if prog.get("drop_epoch") is None and prog["spent_s"] >= args["lr_drop_at"] * budget:
            prog["drop_epoch"] = prog["chunks"]
        elif prog.get("drop_epoch") is not None and prog["spent_s"] < args["lr_drop_at"] * budget:
            prog["drop_epoch"] = None  # a larger budget: back to the full rate until its own last quarter
        overrides = {
            **args["train"],
            "epochs": prog["chunks"] + 1,
            "max_steps_per_epoch": steps,
            "lr_drop_epoch": prog.get("drop_epoch") or 0,
            "lr_drop_factor": args["lr_drop_factor"],
            "seed": prog["chunks"],  # another shuffle per chunk: a chunk is part of an epoch
        }
        fresh = prog["chunks"] == 0 and args["init"]
        t0 = time.perf_counter()
        if kind == "seg":
            cfg = load_config(TrainSegConfig, None, overrides)
            summary = train_seg(
                args["data"],
                args["objects"],
                out,
                cfg,
                resume=True,
                device=args["device"],
                progress=False,
                init=args["init"] if fresh else None,
                init_partial=True,
            )
            # the chunk's figure on the validation split: the SegNet alone, instances found and named
            scores = segmentation_scores(load_seg_checkpoint(out / "seg.pt")[0], args["data"], "val", obj_ids)
            figure = (
                f"loss {summary['history'][-1]['loss']:.3f}, validation found and named "
                f"{100 * scores['found_named']:.1f}% ({scores['false_per_image']:.1f} false / image)"
            )
            _keep_best(prog, scores["found_named"], out, "seg.pt")
        else:
            cfg = load_config(TrainPoseConfig, None, {"lr_schedule": "none", **overrides})
            summary = train_pose(
                args["data"],
                args["objects"],
                out,
                cfg,
                val_split="val",
                resume=True,
                device=args["device"],
                progress=False,
                init=args["init"] if fresh else None,
                init_partial=True,
            )
            val = summary["history"][-1]
            figure = f"validation ADD(-S) {100 * val.get('accuracy_0.1d', float('nan')):.1f}%"
            _keep_best(prog, val.get("accuracy_0.1d", -1), out, "pose.pt")
        dt = time.perf_counter() - t0
        prog["chunks"] += 1
        prog["spent_s"] += dt
        prog["last_chunk_s"] = dt
        progress_file.write_text(json.dumps(prog, indent=1) + "\n")
        _say(f"{kind} chunk {prog['chunks']}: {figure}, {dt:.0f} s ({prog['spent_s']:.0f} of {budget:.0f} s)")


def train_stage(cfg, objects_yaml, data: Path, work: Path, budget_s: float, device: str) -> dict:
    """Both trainers side by side; returns each one's progress."""
    threads = max(1, (os.cpu_count() or 2) // 2)
    init = cfg.init
    if init == "demo":
        from pose_node.install import resolve_checkpoint

        init = str(resolve_checkpoint(None))
    procs = []
    ctx = mp.get_context("spawn")
    for kind in ("seg", "pose"):
        args = {
            "out": str(work / kind),
            "data": str(data),
            "objects": str(objects_yaml),
            "budget_s": budget_s,
            "chunk_steps": cfg.chunk_steps[kind],
            "lr_drop_at": cfg.lr_drop_at,
            "lr_drop_factor": cfg.lr_drop_factor,
            "train": getattr(cfg, kind),
            "init": init,
            "device": device,
            "threads": threads,
        }
        p = ctx.Process(target=_trainer, args=(kind, args), name=f"fit-{kind}")
        p.start()
        procs.append(p)
    for p in procs:
        p.join()
    bad = [p.name for p in procs if p.exitcode != 0]
    if bad:
        raise RuntimeError(f"fit: {', '.join(bad)} failed (exit codes {[p.exitcode for p in procs]}); see above")
    return {k: json.loads((work / k / "fit_progress.json").read_text()) for k in ("seg", "pose")}


def _assemble(work: Path, out: Path, objects_yaml) -> dict:
    """The checkpoint: the best SegNet and the best pose net on validation (the last chunk's where a work
    folder has no best), without optimizer state."""
    from model.inference.checkpoint import export_checkpoint_dir

    tmp = work / "assembled"
    tmp.mkdir(parents=True, exist_ok=True)
    for kind in ("seg", "pose"):
        best = work / kind / f"best_{kind}.pt"
        shutil.copy(best if best.exists() else work / kind / f"{kind}.pt", tmp / f"{kind}.pt")
    return export_checkpoint_dir(tmp, out, objects_yaml)


def fit(
    objects: str | Path,
    out: str | Path,
    hours: float = 8.0,
    meshes: str | Path | None = None,
    work: str | Path | None = None,
    config: FitConfig | None = None,
    device: str = "auto",
    workers: int | None = None,
) -> dict:
    """Run (or go on with) every stage within ``hours`` in all; returns the report."""
    from model.inference.confidence import CONFIDENCE_FILE, load_confidence
    from model.inference.objects import load_object_set, resolved_object_set
    from model.inference.publish import CHOSEN, PUBLISH_FILE, PublishThresholds, write_chosen_thresholds
    from model.offline.evaluate import evaluate

    from .calibrate import calibrate, covariance_on
    from .robustness import THRESHOLD_RULE, SuiteSplit, choose_publish_thresholds

    cfg = config or FitConfig()
    out = Path(out)
    work = Path(work) if work else out.with_name(out.name + ".work")
    work.mkdir(parents=True, exist_ok=True)
    state = FitState(work)
    objects_yaml = work / "objects.yaml"
    resolved_object_set(objects, meshes, objects_yaml)
    names = [o.name for o in load_object_set(objects_yaml)]
    budget_s = hours * 3600.0
    state.data.update(budget_s=budget_s, objects=str(objects), config=asdict(cfg))
    state.save()
    share = {k: v * budget_s for k, v in cfg.shares.items()}
    data = work / "data"
    _say(f"{len(names)} objects, budget {hours:g} h: " + ", ".join(f"{k} {v / 60:.0f} min" for k, v in share.items()))

    render_stage(cfg, objects_yaml, data, state, share["render"], workers)

    t0 = time.perf_counter()
    progress = train_stage(cfg, objects_yaml, data, work, share["train"], device)
    state.add("train", time.perf_counter() - t0)
    version = {k: progress[k]["chunks"] for k in progress} | {
        f"best_{k}_chunk": progress[k].get("best_chunk") for k in progress
    }

    cal = state.stage("calibrate")
    if cal.get("version") != version:
        t0 = time.perf_counter()
        _assemble(work, out, objects_yaml)
        split = SuiteSplit(
            "calib",
            "calib",
            cfg.seed + 2,
            cfg.calib_scenes,
            cfg.split_images_per_scene,
            _synth(cfg, cfg.cameras[0], "calib"),
        )
        try:
            conf, cov = calibrate(
                out,
                data,
                [split],
                work / "calibrate",
                out,
                device=device if device != "auto" else "cpu",
                progress=False,
                objects_yaml=objects_yaml,
                workers=workers,
            )
            cal.update(
                version=version,
                detections=(conf.fitted_on or {}).get("detections"),
                right=(conf.fitted_on or {}).get("right"),
                covariance=cov is not None,
                error=None,
            )
        except ValueError as exc:  # too few detections, or none right: the nets need more training
            (out / CONFIDENCE_FILE).unlink(missing_ok=True)
            cal.update(version=version, detections=None, right=None, covariance=False, error=str(exc))
        state.add("calibrate", time.perf_counter() - t0)
        _say(
            f"confidence not fitted ({cal['error']}): pose_node refuses this checkpoint (unless min_confidence:=0); "
            "run fit again with more hours"
            if cal["error"]
            else f"calibrated on {cal['detections']} detections ({cal['right']} right); covariance "
            f"{'fitted' if cal['covariance'] else 'not fitted (too few published detections)'}"
        )

    rep = state.stage("report")
    if rep.get("version") != version or "thresholds" not in rep:
        t0 = time.perf_counter()
        figures, thresholds = {}, None
        # every detection; the publish thresholds chosen on it (publish.json); what pose_node publishes at
        # them; the pose stage alone
        for masks in ("predicted", "published", "true"):
            publish = None  # every detection
            if masks == "published":
                thresholds = None if cal.get("error") else choose_publish_thresholds(work / "val_predicted")
                chosen = {k: thresholds[k] for k in CHOSEN} if thresholds else {}
                publish = PublishThresholds(**chosen)  # the node's at its defaults, with this publish.json
                if chosen:  # the covariance again, on the calibration detections published at that pair
                    calib = [work / "calibrate" / "calib"]
                    covariance_on(calib, load_confidence(out), publish, out, {"splits": ["calib"]})
            m = evaluate(
                out,
                data,
                "val",
                work / f"val_{masks}",
                gt_masks=masks == "true",
                progress=False,
                min_visib_fract=0.3,
                publish=publish,
            )
            figures[masks] = {
                "add_s_accuracy_0.1d": m["mean"]["add_s_accuracy_0.1d"],
                "per_object": {v["name"]: v["add_s_accuracy_0.1d"] for v in m["per_object"].values()},
                "instances": m["instances"],
            }
        rep.update(version=version, figures=figures, thresholds=thresholds)
        state.add("report", time.perf_counter() - t0)
    if rep["thresholds"]:  # written on every run: ``out`` may be a new directory
        write_chosen_thresholds(out, rep["thresholds"], {"split": "the fit's val", "rule": THRESHOLD_RULE})
        t = rep["thresholds"]
        _say(
            f"publish thresholds (publish.json): min_seg_score {t['min_seg_score']:g}, min_confidence "
            f"{t['min_confidence']:g}: {100 * t['right']:.1f}% right at {t['false_per_image']:.2f} false detections "
            "per image on the validation split"
        )
    else:
        (out / PUBLISH_FILE).unlink(missing_ok=True)
    if quiet_node(rep["figures"]):
        _say(QUIET_NODE)
    report = {
        "objects": str(objects),
        "names": names,
        "budget_h": hours,
        "spent_h": {k: round(state.spent(k) / 3600.0, 3) for k in cfg.shares},
        "train_scenes": state.stage("render").get("train_scenes", 0),
        "images_per_scene": cfg.images_per_scene,
        "seg": progress["seg"],
        "pose": progress["pose"],
        "calibration": cal,
        "publish_thresholds": rep["thresholds"],
        "validation": rep["figures"],
        "checkpoint": str(out),
        "machine": _machine(device),
    }
    (out / f"{REPORT}.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / f"{REPORT}.md").write_text(report_markdown(report))
    state.save()
    _say(f"wrote {out} ({out / (REPORT + '.md')})")
    return report


def _machine(device: str) -> str:
    """This machine in words: CPU, cores, and the training device."""
    import platform

    import torch

    cpu = platform.processor() or platform.machine()
    try:  # the model name where the kernel gives it (Linux)
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    dev = "cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device)
    gpu = f", {torch.cuda.get_device_name(0)}" if dev.startswith("cuda") else ""
    return f"{cpu}, {os.cpu_count()} cores, trained on {dev}{gpu}"


QUIET_NODE = (
    "warning: at pose_node's publish thresholds for it (min_seg_score, min_confidence, ...) few of this "
    "checkpoint's detections are published: run fit again with more hours, or give the node masks "
    "(use_external_mask)"
)


def quiet_node(figures: dict) -> bool:
    """Whether what the node publishes scores under a quarter of what every detection scores (the fit's
    validation figures): a first stage too unsure for the node's thresholds."""
    every = figures["predicted"]["add_s_accuracy_0.1d"]
    published = figures.get("published", {}).get("add_s_accuracy_0.1d")
    return published is not None and every > 0 and published < 0.25 * every


def report_markdown(r: dict) -> str:
    from .robustness import THRESHOLD_RULE

    v = r["validation"]
    lines = [
        f"# rgbd-pose fit: {r['objects']}",
        "",
        f"Machine: {r.get('machine', '?')}.",
        f"Budget {r['budget_h']:g} h; spent "
        + ", ".join(f"{k} {60 * h:.0f} min" for k, h in r["spent_h"].items())
        + ".",
        f"Training data: {r['train_scenes']} scenes x {r['images_per_scene']} images.",
        f"SegNet: {r['seg']['chunks']} chunks, "
        + (
            f"the best on validation (chunk {r['seg']['best_chunk']}: {100 * r['seg']['best']:.1f}% of the instances "
            "found and named) kept"
            if r["seg"].get("best_chunk")
            else "the last kept"
        )
        + f"; pose net: {r['pose']['chunks']} chunks, the best (chunk {r['pose'].get('best_chunk')}) kept.",
        f"Confidence not fitted ({r['calibration']['error']}): pose_node refuses this checkpoint unless "
        "min_confidence:=0."
        if r["calibration"].get("error")
        else f"Confidence fitted on {r['calibration'].get('detections')} detections "
        f"({r['calibration'].get('right')} right); covariance "
        f"{'fitted' if r['calibration'].get('covariance') else 'not fitted'}.",
        (
            f"Publish thresholds (publish.json, chosen on the validation split: {THRESHOLD_RULE}): min_seg_score "
            f"{(r['publish_thresholds'] or {}).get('min_seg_score', 0):g}, min_confidence "
            f"{(r['publish_thresholds'] or {}).get('min_confidence', 0):g}."
            if r.get("publish_thresholds")
            else "No publish thresholds chosen (publish.json): pose_node's defaults apply."
        ),
        "",
        "Validation split (the fit's generator, its own seed), mean ADD(-S) at 0.1 d, instances at least 30% visible:",
        "",
        "| object | end to end, every detection | end to end, as pose_node publishes (its publish thresholds) "
        "| true masks |",
        "|---|---|---|---|",
    ]
    pub = v.get("published", {"per_object": {}, "add_s_accuracy_0.1d": float("nan")})
    fmt = lambda x: "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"  # noqa: E731
    for name in r["names"]:
        p, n, t = (x["per_object"].get(name) for x in (v["predicted"], pub, v["true"]))
        lines.append(f"| {name} | {fmt(p)} | {fmt(n)} | {fmt(t)} |")
    lines.append(
        f"| **mean** | **{fmt(v['predicted']['add_s_accuracy_0.1d'])}** | **{fmt(pub['add_s_accuracy_0.1d'])}** | "
        f"**{fmt(v['true']['add_s_accuracy_0.1d'])}** |"
    )
    if quiet_node(v):
        lines += ["", f"**{QUIET_NODE[0].upper() + QUIET_NODE[1:]}.**"]
    return "\n".join(lines) + "\n"
