"""Every training setting in one dataclass, loaded from / saved to a JSON or YAML file.

Resolution order (later wins): the dataclass defaults, the dataset preset (`H_th`, `vox_loss`), a config file
(`--config FILE`, JSON or YAML; keys are the field names below), then the options given on the
command line. The resolved config is saved as RUN_DIR/config.json and a resumed run reads it back.

Paper defaults (its Implementation Details): loss weights beta 0.5, lambda 0.1, mu 3.0,
nu 1.0, gamma linear 1 -> 0 over the epochs; entropy threshold H_th 1.6 (nuScenes) and 1.8
(SemanticKITTI, ScribbleKITTI), natural log; near 2.3 m, far 50 m, 458 samples (read from the
store's rays group, which must agree); NeRF head 2 layers, 64 hidden; Cylinder3D width 32.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from segprep import strict_json
from segprep.atomic_file import atomic_write
from segprep.errors import InputError, read_text
from segprep.train.losses import LossConfig
from segprep.train.pseudo_labels import ENTROPY_THRESHOLDS
from segprep.train.run_dir import CHECKPOINT_NAME, CONFIG_NAME

__all__ = ["BACKENDS", "MODES", "RESUME_MUTABLE", "TrainConfig", "fixed_setting_changes", "load_config_file",
           "refuse_fixed_changes", "resolve_config", "restart_config", "resume_config"]

MODES = ("nerf", "sup-only", "no-sam", "perspective")
BACKENDS = ("auto", "torch", "spconv")  # sparse convolutions (segprep.train.device.resolve_backend)
NEEDS_RAYS = ("nerf", "no-sam")
NEEDS_MASKS = ("nerf", "perspective")
HAS_NERF_HEAD = ("nerf", "no-sam")
# ScribbleKITTI labels ~8 % of the points (scribbles), so a voxel's majority vote is mostly ignore: its
# authors' Cylinder3D (ouenal/scribblekitti) computes the loss on the points' logits instead
VOX_LOSS_PRESETS = {"scribblekitti": "points"}

# settings a resumed run may change (everything else must equal the saved config)
RESUME_MUTABLE = ("max_steps", "workers", "device", "root", "store", "threads", "prefetch_factor", "val_every")


@dataclass
class TrainConfig:
    # --- data -----------------------------------------------------------------------------
    dataset: str = ""  # nuscenes | semantickitti | scribblekitti
    root: str = ""  # dataset root (scans and labels are read from it)
    store: str = ""  # segprep store with views, scans (+ rays, masks per mode)
    version: str | None = None  # nuScenes version; default: the store's
    mode: str = "nerf"  # nerf | sup-only | no-sam | perspective
    labeled_fraction: float | None = None  # override the store's scans/labeled with a seeded draw ...
    labeled_list: str | None = None  # ... or a LaserMix-style list file
    split_seed: int = 0  # seed of the --labeled-fraction draw
    batch_labeled: int = 1  # labeled scans per batch and process
    batch_unlabeled: int = 1  # unlabeled scans per batch and process (0 in sup-only)
    workers: int = 0  # DataLoader worker processes (the validation: threads reading its scans)
    prefetch_factor: int = 2  # batches each worker loads ahead (workers > 0)
    max_points: int | None = None  # random subset of at most this many points per scan (smoke tests; None = all)
    rays_per_view: int | None = None  # random subset of at most this many stored rays per view (None = all)
    perspective_transform: str = "capture_time"  # perspective mode: views/T_lidar_cam ("capture_time") or
    #                                              views/T_lidar_cam_lidar_time ("lidar_time", the plain rig projection)
    # --- augmentation (Cylinder3D's, applied to points, ray origins and ray directions alike) ----
    augment: bool = True
    rotate_deg: float = 45.0  # rotation about z, uniform in [-rotate_deg, rotate_deg] (Cylinder3D: +-45)
    flip: bool = True  # none / x / y / both, uniformly
    scale_min: float = 0.95  # x and y scaled by U(scale_min, scale_max) (Cylinder3D scales x, y only)
    scale_max: float = 1.05
    translate_std: float = 0.1  # translation N(0, std) per axis
    # --- model ----------------------------------------------------------------------------
    width: int = 32  # Cylinder3D init width C (voxel features 4C)
    backend: str = "auto"  # sparse conv backend: auto | torch | spconv
    nerf_hidden: int = 64
    density_bias: float | None = None  # initial bias of the density output (None: PyTorch's init, as the paper)
    # Not in the paper (an experiment on its density bootstrap, README "Experiment"): per labeled scan, render
    # this many rays from the LiDAR through labeled points and supervise them with the points' classes
    # (weight lidar_ray_weight, mu CE + nu Lovasz), which gives the density a signal from the start. 0 = off.
    lidar_rays: int = 0
    lidar_ray_weight: float = 1.0
    # --- losses and pseudo-labels ---------------------------------------------------------
    beta: float = 0.5  # L3D_vox
    lam: float = 0.1  # L2D_nerf (and the perspective mode's 3D pseudo-label term)
    mu: float = 3.0  # cross-entropy weight in every term
    nu: float = 1.0  # Lovasz weight in every term
    gamma_start: float = 1.0  # L3D_nerf weight, linear per epoch from gamma_start ...
    gamma_end: float = 0.0  # ... to gamma_end at the last epoch
    vox_loss: str | None = None  # L3D_vox on voxel labels by majority vote ("voxels", Cylinder3D) or on points;
    # None = the dataset preset (VOX_LOSS_PRESETS)
    entropy_threshold: float | None = None  # H_th; None = the dataset preset
    entropy_log_base: float = math.e
    perspective_entropy_filter: bool = False  # perspective mode: also require H_S < H_th (the paper's ablation: no)
    # --- optimisation ---------------------------------------------------------------------
    epochs: int = 40
    max_steps: int | None = None  # stop after this many optimizer steps in total (smoke runs, CI)
    lr: float = 1e-3  # peak learning rate of the one-cycle schedule
    weight_decay: float = 0.01
    schedule: str = "onecycle"  # onecycle | constant
    pct_start: float = 0.3  # OneCycleLR
    div_factor: float = 25.0
    final_div_factor: float = 1e4
    grad_clip: float | None = None  # max gradient norm (None = no clipping)
    amp: str = "auto"  # auto (bf16 if the GPU supports it, else fp16; off on CPU) | bf16 | fp16 | off
    # --- run ------------------------------------------------------------------------------
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    deterministic: bool = False  # torch.use_deterministic_algorithms (warn_only) and cudnn.deterministic
    threads: int | None = None  # torch.set_num_threads in the main process (None = leave)
    log_every: int = 1  # metrics line every N steps
    checkpoint_every: int | None = None  # also checkpoint every N steps (always: every epoch and at the end)
    val_every: int = 0  # validate (mIoU on val_split, model_best.pt) every N epochs and the run's last step; 0 = never
    val_split: str = "val"
    near: float | None = None  # sample range and count along rays: None = the store's rays parameters
    far: float | None = None
    samples: int | None = None
    extra: dict = field(default_factory=dict)  # free-form notes kept with the run

    # ---------------------------------------------------------------------------------------

    def loss_config(self) -> LossConfig:
        return LossConfig(beta=self.beta, lam=self.lam, mu=self.mu, nu=self.nu, gamma_start=self.gamma_start,
                          gamma_end=self.gamma_end)

    @property
    def threshold(self) -> float:
        if self.entropy_threshold is not None:
            return float(self.entropy_threshold)
        return ENTROPY_THRESHOLDS[self.dataset]

    @property
    def vox_loss_on(self) -> str:
        """"voxels" or "points": `vox_loss`, or the dataset preset."""
        return self.vox_loss or VOX_LOSS_PRESETS.get(self.dataset, "voxels")

    @property
    def uses_rays(self) -> bool:
        return self.mode in NEEDS_RAYS

    @property
    def uses_masks(self) -> bool:
        return self.mode in NEEDS_MASKS

    @property
    def has_nerf_head(self) -> bool:
        return self.mode in HAS_NERF_HEAD

    @property
    def unlabeled_per_batch(self) -> int:
        return 0 if self.mode == "sup-only" else int(self.batch_unlabeled)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, doc: dict, where: str | Path | None = None) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(doc) - names)
        if unknown:
            raise InputError(where, f"unknown training setting {unknown[0]!r}"
                                    + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else ""))
        cfg = cls(**doc)
        return cfg

    def save(self, path: str | Path) -> None:
        atomic_write(Path(path), (strict_json.dumps(self.to_dict(), indent=1, sort_keys=True) + "\n").encode())

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        return cls.from_dict(load_config_file(path), path)

    def validate(self) -> TrainConfig:
        """Refuse impossible settings (InputError); returns self."""
        from segprep.datasets import DATASETS, split_names

        def bad(problem, setting=None):
            raise _setting_error(problem, setting)

        self._check_types()
        if not self.dataset:
            bad("--dataset is required", "dataset")
        if self.dataset not in DATASETS:
            bad(f"unknown dataset {self.dataset!r} (expected one of {', '.join(DATASETS)})", "dataset")
        if not self.root:
            bad("--root is required", "root")
        if not self.store:
            bad("--store is required", "store")
        if self.mode not in MODES:
            bad(f"unknown mode {self.mode!r} (expected one of {', '.join(MODES)})", "mode")
        if self.labeled_fraction is not None and self.labeled_list is not None:
            bad("give --labeled-fraction or --labeled-list, not both", ("labeled_fraction", "labeled_list"))
        if self.batch_labeled < 1:
            bad("--batch-labeled must be at least 1", "batch_labeled")
        if self.mode != "sup-only" and self.batch_unlabeled < 1:
            bad(f"mode {self.mode} needs --batch-unlabeled of at least 1", ("batch_unlabeled", "mode"))
        if self.epochs < 1:
            bad("--epochs must be at least 1", "epochs")
        if self.max_steps is not None and self.max_steps < 1:
            bad("--max-steps must be at least 1", "max_steps")
        if self.width < 1 or self.nerf_hidden < 1:
            bad("--width and nerf_hidden must be positive", ("width", "nerf_hidden"))
        if self.workers < 0:
            bad("--workers must be >= 0", "workers")
        if self.vox_loss not in (None, "voxels", "points"):
            bad(f"vox_loss must be 'voxels' or 'points', got {self.vox_loss!r}", "vox_loss")
        if self.schedule not in ("onecycle", "constant"):
            bad(f"schedule must be 'onecycle' or 'constant', got {self.schedule!r}", "schedule")
        if self.backend not in BACKENDS:
            bad(f"backend must be {', '.join(BACKENDS[:-1])} or {BACKENDS[-1]}, got {self.backend!r}", "backend")
        if self.amp not in ("auto", "bf16", "fp16", "off"):
            bad(f"amp must be auto, bf16, fp16 or off, got {self.amp!r}", "amp")
        if self.perspective_transform not in ("capture_time", "lidar_time"):
            bad(f"perspective_transform must be 'capture_time' or 'lidar_time', got {self.perspective_transform!r}",
                "perspective_transform")
        if not 0 < self.scale_min <= self.scale_max:
            bad("need 0 < scale_min <= scale_max", ("scale_min", "scale_max"))
        if self.lidar_rays < 0 or self.lidar_ray_weight < 0:
            bad("lidar_rays and lidar_ray_weight must be >= 0", ("lidar_rays", "lidar_ray_weight"))
        if self.lidar_rays and not self.has_nerf_head:
            bad(f"lidar_rays needs a NeRF head (modes nerf, no-sam), not mode {self.mode}", ("lidar_rays", "mode"))
        if self.val_every < 0:
            bad("--val-every must be >= 0 (0: no validation)", "val_every")
        if self.val_split not in split_names(self.dataset):  # checked unused too: --val-every may come on resume
            bad(f"val_split {self.val_split!r} is no split of {self.dataset} (expected one of "
                f"{', '.join(split_names(self.dataset))})", "val_split")
        for name in ("max_points", "rays_per_view", "log_every", "checkpoint_every", "samples", "threads",
                     "prefetch_factor"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                bad(f"{name} must be at least 1", name)
        for name in ("lr", "div_factor", "final_div_factor", "grad_clip", "entropy_threshold"):  # 0 would learn nothing
            v = getattr(self, name)
            if v is not None and v <= 0:
                bad(f"{name} must be positive, got {v}", name)
        for name in ("weight_decay", "beta", "lam", "mu", "nu", "gamma_start", "gamma_end", "rotate_deg",
                     "translate_std"):
            if getattr(self, name) < 0:
                bad(f"{name} must be >= 0, got {getattr(self, name)}", name)
        if not 0 < self.pct_start < 1:
            bad(f"pct_start must be in (0, 1), got {self.pct_start}", "pct_start")
        if self.entropy_log_base <= 1:
            bad(f"entropy_log_base must be above 1, got {self.entropy_log_base}", "entropy_log_base")
        # numpy takes non-negative seeds only, torch.manual_seed none from 2**64 on: a bad seed would fail at the
        # first step, with config.json written (a rerun is refused: "already holds a run")
        for name in ("seed", "split_seed"):
            if not 0 <= getattr(self, name) < 2**64:
                bad(f"{name} must be a non-negative integer below 2**64, got {getattr(self, name)}", name)
        if self.labeled_fraction is not None and not 0 < self.labeled_fraction <= 1:
            bad(f"--labeled-fraction must be in (0, 1], got {self.labeled_fraction}", "labeled_fraction")
        if self.split_seed != 0 and self.labeled_fraction is None:  # it would be ignored (0: the default, recorded)
            bad(f"split_seed {self.split_seed} seeds the labeled_fraction draw, and no labeled_fraction is set",
                "split_seed")
        return self

    def _check_types(self) -> None:
        """Each setting of its annotated type (a config file can hold anything); finite numbers; an integral float
        where an int is due becomes that int."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kinds = [k.strip() for k in str(f.type).split("|")]
            if v is None and "None" in kinds:
                continue
            kind = kinds[0]
            if kind == "int" and isinstance(v, float) and v.is_integer():
                v = int(v)
                setattr(self, f.name, v)
            if kind == "float" and isinstance(v, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
                try:
                    v = float(v)
                    setattr(self, f.name, v)
                except ValueError:
                    pass
            ok = {"bool": lambda: isinstance(v, bool),
                  "int": lambda: isinstance(v, int) and not isinstance(v, bool),
                  "float": lambda: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
                  "str": lambda: isinstance(v, str),
                  "dict": lambda: isinstance(v, dict)}[kind]()
            if not ok:
                want = {"bool": "true or false", "int": "an integer", "float": "a finite number", "str": "a string",
                        "dict": "a mapping"}[kind]
                raise _setting_error(f"{f.name} must be {want}" + (" or null" if "None" in kinds else "")
                                     + f", got {v!r}", f.name)


def load_config_file(path: str | Path) -> dict:
    """A config file's mapping: JSON (.json) or YAML (.yaml / .yml, needs PyYAML)."""
    path = Path(path)
    text = read_text(path, "config file")
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise InputError(path, "YAML config files need PyYAML (pip install pyyaml), or use JSON") from None
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise InputError(path, f"not valid YAML ({str(e).splitlines()[0]})") from None
    else:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise InputError(path, "a config file must hold a mapping of setting names to values")
    return {str(k).replace("-", "_"): v for k, v in doc.items()}


PATH_SETTINGS = ("root", "store", "labeled_list")


def _absolute_paths(doc: dict) -> dict:
    """Path settings made absolute (relative ones are relative to the working directory), so that a run
    can be resumed from anywhere."""
    return {k: (str(Path(v).expanduser().resolve()) if k in PATH_SETTINGS and v else v) for k, v in doc.items()}


def _setting_error(problem: str, setting: str | tuple[str, ...] | None) -> InputError:
    e = InputError(None, problem)
    e.settings = (setting,) if isinstance(setting, str) else tuple(setting or ())  # told with their file's name
    return e


def _told_with_file(e: InputError, files: dict[str, str | Path | None]) -> InputError:
    """`e`, or, where the refused setting's value came from a file (`files`: setting -> file), `e` naming it."""
    where = [files[k] for k in getattr(e, "settings", ()) if files.get(k) is not None]
    return InputError(where[0], e.problem) if e.path is None and where else e


def _validated(doc: dict, files: dict[str, str | Path | None]) -> TrainConfig:
    """TrainConfig of `doc`, validated; a refused setting from a file is told with its name (`_told_with_file`)."""
    try:
        return TrainConfig.from_dict(doc, files.get("")).validate()
    except InputError as e:
        raise _told_with_file(e, files) from None


def run_config(run_dir: str | Path, overrides: dict, config_file: str | Path | None = None,
               resume: bool = False) -> TrainConfig:
    """The config `segprep train --out RUN_DIR [--resume]` runs with: a new run's (resolve_config); a resumed
    run's saved config with only RESUME_MUTABLE settings changed (resume_config); a run that stopped before its
    first checkpoint kept nothing, so it starts over with any setting changed (restart_config). A split_seed given
    in `overrides` without a labeled_fraction is refused: it would be ignored, silently."""
    if not resume:
        cfg = resolve_config(overrides, config_file)
    else:
        saved_file = Path(run_dir) / CONFIG_NAME
        if not saved_file.is_file():
            raise InputError(run_dir, f"nothing to resume: no {CONFIG_NAME} in this run directory")
        saved = TrainConfig.load(saved_file)
        if (Path(run_dir) / CHECKPOINT_NAME).is_file():
            cfg = resume_config(saved, overrides, config_file)
        else:
            cfg = restart_config(saved, saved_file, overrides, config_file)
    if overrides.get("split_seed") is not None and cfg.labeled_fraction is None:
        raise InputError(None, "--split-seed seeds the --labeled-fraction draw: give --labeled-fraction too")
    return cfg


def resolve_config(overrides: dict, config_file: str | Path | None = None) -> TrainConfig:
    """Defaults <- config file <- `overrides` (None values are ignored), validated."""
    return _layered({}, None, overrides, config_file)


def restart_config(saved: TrainConfig, saved_file: str | Path, overrides: dict,
                   config_file: str | Path | None = None) -> TrainConfig:
    """The config of a run that stopped before its first checkpoint, started over (`--resume`): nothing of it was
    kept, so any setting may change; the saved ones (`saved_file`, its config.json) <- config file <- `overrides`."""
    return _layered(saved.to_dict(), saved_file, overrides, config_file)


def _layered(base: dict, base_file: str | Path | None, overrides: dict,
             config_file: str | Path | None) -> TrainConfig:
    """`base` (from `base_file`) <- config file <- `overrides` (None values ignored), validated; a refused value is
    told with the file it came from (an unknown setting: with the config file)."""
    doc = load_config_file(config_file) if config_file is not None else {}
    given = {k: v for k, v in overrides.items() if v is not None}
    files = {**{k: base_file for k in base}, **{k: config_file for k in doc}, **{k: None for k in given},
             "": config_file}
    return _validated(_absolute_paths({**base, **doc, **given}), files)


def resume_config(saved: TrainConfig, overrides: dict, config_file: str | Path | None = None) -> TrainConfig:
    """The saved config of a run being resumed, with only RESUME_MUTABLE settings changed."""
    doc = load_config_file(config_file) if config_file is not None else {}
    given = {k: v for k, v in overrides.items() if v is not None}
    files = {**{k: config_file for k in doc if k not in given}, "": config_file}
    doc = _absolute_paths({**doc, **given})
    base = saved.to_dict()
    unknown = sorted(set(doc) - set(base))
    if unknown:
        raise InputError(files.get(unknown[0]), f"unknown training setting {unknown[0]!r}")
    # the given values as a fresh run reads them (YAML's 2e-3 is a string, a float 3.0 an int), to compare
    try:
        read = TrainConfig.from_dict({**base, **doc})
        read._check_types()
    except InputError as e:
        raise _told_with_file(e, files) from None
    refuse_fixed_changes(base, {k: getattr(read, k) for k in doc}, shown=doc)
    cfg = dataclasses.replace(saved, **{k: getattr(read, k) for k in doc if k in RESUME_MUTABLE})
    return _validated(cfg.to_dict(), files)


def refuse_fixed_changes(before: dict, after: dict, shown: dict | None = None) -> None:
    """InputError for the first setting outside RESUME_MUTABLE that `after` changes from `before` (configs' dicts;
    `shown`: the values as the user gave them)."""
    changed = fixed_setting_changes(before, after)
    if changed:
        k = changed[0]
        raise InputError(None, f"cannot change {k} when resuming (run has {before.get(k)!r}, given "
                               f"{(shown or after)[k]!r}); only {', '.join(RESUME_MUTABLE)} may change")


def fixed_setting_changes(before: dict, after: dict) -> list[str]:
    """The settings outside RESUME_MUTABLE whose values differ between two configs' dicts (as a resume compares);
    a setting `before` lacks (a config of an earlier segprep) had its default."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    return [k for k in after if k not in RESUME_MUTABLE and (k in before or k in defaults)
            and _normal(after[k]) != _normal(before.get(k, defaults.get(k)))]


def _normal(v):
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v
