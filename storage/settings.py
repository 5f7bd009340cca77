"""One settings object for the whole factory.

Values come, highest priority first, from: explicit keyword arguments, environment variables
(``HOSTPG_HOME``, ``HOSTPG_DEVICE``, ...), a TOML file (``$HOSTPG_CONFIG`` or ``./hostpg.toml``),
then the defaults below. The defaults are the embedded mode: everything lives under one data
root and nothing has to be started by hand.
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

Device = Literal["cpu", "cuda", "auto"]


def config_file_path() -> Path:
    """The TOML file read for settings: ``$HOSTPG_CONFIG`` or ``hostpg.toml`` in the cwd."""
    return Path(os.environ.get("HOSTPG_CONFIG", "hostpg.toml"))


class QualityThresholds(BaseModel):
    """Pass/fail limits of the quality gate (tasks/quality.py), tuned on the ``cpu`` HOPG profile.

    Reference numbers (benchmarks/RESULTS.md, 21 views x 30 frames at 128 px, GT-noise inputs of
    3 deg / 5 mm per frame): held-out PSNR 26.1 dB (22.5 with the baseline colour model), max
    penetration 0.49 mm (13.4 without the offline collision phase), object error 2.4 deg / 3.6 mm,
    hand MPVPE 6.8 mm (7.7 before), surface accuracy 2.2 mm, albedo PSNR 18.3 dB (17.0 baseline).
    Each limit passes those runs with a margin and fails a diverged or collision-free fit. Override
    one with ``HOSTPG_QUALITY__<FIELD>=value`` or a ``[quality]`` table in hostpg.toml.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # ---- self-consistency: work on real captures ---------------------------------------------
    min_heldout_psnr_db: float = Field(
        20.0, description="Held-out-view PSNR of the HOPG renders vs the captured images. A good cpu run "
        "gives 26 dB, the baseline colour model 22.5 dB; a misaligned or diverged fit drops below 20 dB.")
    min_mask_iou: float = Field(
        0.7, description="IoU of the exported object mesh's silhouette, posed by HOPG, with HOST's object "
        "masks over every view and frame, outside the pixels HOST calls hand (recomputed by the gate from "
        "the run's host/, hopg/ and export/; skipped without host/): below 0.7 the fit and the segmentation "
        "disagree on where the object is.")
    min_hand_mask_iou: float = Field(
        0.6, description="IoU of the fitted hands' silhouettes with the pixels HOST calls hand (left and "
        "right together), over every view and every other frame (skipped without HOST's class maps). HOST's "
        "merged hand masks are good (0.88-0.89 against the truth on the journey captures) where its hand "
        "parameters are not: hands fitted ~9-10 cm off score 0.37-0.38, hands 3-7 mm off 0.76-0.91 "
        "(against the true masks, GT + noise batch).")
    max_penetration_mm: float = Field(
        2.0, description="Deepest hand vertex inside the object. The offline collision phase leaves "
        "< 1 mm (0.49 on the cpu run); without it the cpu run reaches 13 mm.")
    max_object_jitter_mm: float = Field(
        15.0, description="Mean |second difference| of the object translation per frame. GT motion has "
        "~0.2 mm; independent per-frame errors give ~2.5x their size: ~9 mm for the cpu run's 3.6 mm, "
        "~11 mm for the unrefined 5 mm GT-noise inputs; a pose that jumps by centimetres exceeds 15.")
    max_object_jitter_deg: float = Field(
        6.0, description="Mean |second difference| of the frame-to-frame object rotation. GT motion has "
        "~0.3 deg; the unrefined 3 deg GT-noise inputs give ~4 deg, the cpu run's 2.4 deg errors less; a "
        "flipped or spinning pose exceeds 6.")
    max_hand_jitter_mm: float = Field(
        30.0, description="Mean |second difference| of hand vertices over frames where the hand is "
        "present (worst hand). A hand entering the synthetic scene already has ~13 mm, per-frame "
        "errors of the cpu run (MPVPE 6.8 mm) add ~16 mm; an exploding hand fit exceeds 30.")
    min_icp_fitness_median: float = Field(
        0.8, description="Median ICP inlier fraction of the tracking stage (when the run has track/). "
        "Good tracks give ~1.0; frames below 0.5 are rejected by ICP itself.")
    max_icp_rejected_fraction: float = Field(
        0.25, description="Share of frames whose ICP alignment was rejected (PGO pose kept). A good "
        "track rejects none; 10 of 12 rejected is a failed track.")
    min_object_mesh_vertices: int = Field(
        100, description="Vertices of the exported object mesh (TSDF of HOPG's depth). Thousands on a good "
        "run; an empty or near-empty mesh means the fused depth never agreed.")
    # ---- accuracy against ground truth: synthetic captures only ------------------------------
    max_object_rotation_err_deg: float = Field(
        4.0, description="Median object rotation error vs gt/. The cpu run reaches 2.4 deg from 3 deg "
        "inputs; a fit that ends worse than its GT-noise inputs by a third has failed.")
    max_object_translation_err_mm: float = Field(
        6.0, description="Median object translation error vs gt/. The cpu run reaches 3.6 mm from 5 mm "
        "inputs; a fit that ends worse than its inputs by a fifth has failed.")
    max_hand_mpvpe_mm: float = Field(
        10.0, description="Mean per-vertex hand error vs gt/ (MPVPE). The cpu run: 7.7 -> 6.8 mm.")
    max_surface_accuracy_mm: float = Field(
        4.0, description="Median distance of the predicted object+hand surfaces to the GT surfaces "
        "(the paper's Surface Accuracy). The cpu run: 2.2 mm.")
    min_albedo_psnr_db: float = Field(
        0.0, description="Held-out object albedo PSNR vs gt/ (scale-aligned; recorded only when the fit "
        "runs at the capture's resolution). Reported, not gated, by default (0): it depends on the texture "
        "and the resolution more than on the fit's health (cpu run, checker at 128 px: 18.3 dB, baseline "
        "colours 17.0; the demo's noise-textured blob at 96 px: 12.3 dB). Set it to gate an ablation.")


class RetrainSettings(BaseModel):
    """The pseudo-label retraining loop (flows/retrain.py): data mixture, schedule, promotion.

    Override one with ``HOSTPG_RETRAIN__<FIELD>=value`` or a ``[retrain]`` table in hostpg.toml.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    pseudo_fraction: float = Field(
        0.5, ge=0.0, le=1.0, description="Share of training chunks drawn from pseudo-labelled captures "
        "(the rest from synthetic ones); 0 = synthetic only.")
    steps: int = Field(200, ge=1, description="Fine-tuning steps per retraining run.")
    lr: float = Field(1e-5, gt=0, description="Base learning rate (the paper's stage 2: 1e-5).")
    warmup_steps: int = Field(20, ge=0, description="Linear warm-up steps of the learning rate.")
    views: int = Field(4, ge=2, description="Views per training chunk (CPU cost grows with it).")
    synthetic_seeds: str = Field("1000-1007", description="Seeds of the synthetic training captures "
                                 "(synthesised into the store as synth-train-s<seed> when missing).")
    validation_seeds: str = Field("9000-9001", description="Seeds of the held-out synthetic validation "
                                  "captures (synth-val-s<seed>): the primary metric is measured on them.")
    synthetic_views: int = Field(12, ge=4, description="Cameras of synthesised training/validation captures.")
    synthetic_frames: int = Field(16, ge=5, description="Frames of synthesised captures.")
    synthetic_size: int = Field(64, ge=32, description="Image side of synthesised captures (px).")
    pseudo_validation_fraction: float = Field(
        0.2, ge=0.0, lt=1.0, description="Pseudo-labelled captures held out for validation (chosen by a "
        "stable hash of the capture id, so the split does not move as captures arrive).")
    min_frame_psnr_db: float = Field(
        22.0, description="Pseudo-label quality filter: frames whose HOPG render reaches less PSNR "
        "against the captured images (all views) are not trained on.")
    promotion_iou_margin: float = Field(
        0.01, ge=0.0, description="A candidate's held-out object / hand mask IoU counts as better (worse) "
        "than the champion's when higher (lower) by more than this.")
    promotion_relative_margin: float = Field(
        0.02, ge=0.0, description="A held-out error (depth AbsRel, object rotation, hand MPJPE) counts as "
        "better (worse) when lower (higher) than the champion's by more than this share of it. The "
        "candidate is promoted when one figure is better and none is worse.")


class Settings(BaseSettings):
    """Effective configuration of hostpg (see module docstring for the precedence)."""

    model_config = SettingsConfigDict(env_prefix="HOSTPG_", env_nested_delimiter="__", extra="forbid",
                                      frozen=True)

    home: Path = Field(Path(".hostpg"), description="Data root: captures, assets, manifest, MLflow.")
    device: Device = Field("auto", description="Torch device: cpu, cuda, or auto (cuda when present).")
    mlflow_tracking_uri: str | None = Field(
        None, description="MLflow tracking URI; unset = SQLite file under the data root."
    )
    prefect_api_url: str | None = Field(
        None, description="Prefect API URL; unset = Prefect's ephemeral in-process API."
    )
    ray_address: str | None = Field(None, description="Ray cluster address; unset = a local Ray.")
    batch_concurrency: int = Field(
        1, ge=1, description="Captures whose HOST + tracking stages run at once in a batch (HOPG jobs are "
        "scheduled by Ray on its own resources).")
    stage_retries: int = Field(2, ge=0, description="Prefect retries of a stage after a transient fault "
                               "(bad inputs are never retried).")
    stage_retry_delay_s: float = Field(2.0, ge=0, description="Seconds between a stage's retries.")
    stage_timeout_s: float | None = Field(
        None, gt=0, description="Prefect timeout of the HOST and tracking stages (None = none). HOPG's "
        "limit is hopg_time_limit_s, enforced by Ray, since a timeout cannot stop code inside C/CUDA.")
    hopg_time_limit_s: float = Field(
        4 * 3600.0, gt=0, description="Wall-clock limit of one HOPG job; the Ray worker is killed after it.")
    hopg_max_retries: int = Field(2, ge=0, description="Ray retries of a HOPG job whose worker died; "
                                  "the job resumes from its checkpoint.")
    hopg_cpus_per_job: int = Field(1, ge=1, description="CPUs (torch threads) per HOPG job without a GPU.")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "WARNING", description="Log level of hostpg's structured logs (quiet by default)."
    )
    quality: QualityThresholds = Field(
        default_factory=QualityThresholds,
        description="Quality-gate thresholds (HOSTPG_QUALITY__MIN_HELDOUT_PSNR_DB=20, or [quality] in TOML).")
    retrain: RetrainSettings = Field(
        default_factory=RetrainSettings,
        description="Pseudo-label retraining (HOSTPG_RETRAIN__STEPS=200, or [retrain] in TOML).")

    @field_validator("home", mode="after")
    @classmethod
    def _absolute_home(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        toml = TomlConfigSettingsSource(settings_cls, toml_file=config_file_path())
        return (init_settings, env_settings, toml)

    # ---- derived locations -------------------------------------------------------------
    @property
    def captures_dir(self) -> Path:
        return self.home / "captures"

    @property
    def assets_dir(self) -> Path:
        return self.home / "assets"

    @property
    def manifest_dir(self) -> Path:
        return self.home / "manifest"

    @property
    def batches_dir(self) -> Path:
        return self.home / "batches"

    @property
    def landing_dir(self) -> Path:
        return self.home / "landing"

    @property
    def effective_mlflow_uri(self) -> str:
        return self.mlflow_tracking_uri or f"sqlite:///{self.home / 'mlflow.db'}"

    @cached_property
    def torch_device(self) -> str:
        """Resolve ``auto`` to ``cuda`` when torch sees a GPU; importing torch only when asked."""
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def describe(self) -> dict[str, Any]:
        """The effective settings with their sources resolved, for ``hostpg config``."""
        return {
            "config_file": f"{config_file_path()} ({'found' if config_file_path().exists() else 'absent'})",
            "home": str(self.home),
            "device": self.device,
            "mlflow_tracking_uri": self.effective_mlflow_uri,
            "prefect_api_url": self.prefect_api_url or "(ephemeral)",
            "ray_address": self.ray_address or "(local)",
            "log_level": self.log_level,
            **{k: getattr(self, k) for k in ("batch_concurrency", "stage_retries", "stage_retry_delay_s",
                                             "stage_timeout_s", "hopg_time_limit_s", "hopg_max_retries",
                                             "hopg_cpus_per_job")},
            **{f"quality.{k}": v for k, v in self.quality.model_dump().items()},
            **{f"retrain.{k}": v for k, v in self.retrain.model_dump().items()},
        }


def get_settings(**overrides: Any) -> Settings:
    """Read settings now (environment and TOML are read at each call, never cached globally)."""
    return Settings(**overrides)
