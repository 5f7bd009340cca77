"""The HOST model registry (MLflow): which checkpoint the processing flows load.

Processing flows ask for ``champion``: the model version the alias ``champion`` of the
registered model ``host`` points to, downloaded once into HOSTPG_HOME/models/. An empty
registry (a fresh install) falls back to the checkpoint shipped in the repository, so the
factory works before any retraining. The retraining flow (issue 9) registers candidates and
moves the alias.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
from functools import lru_cache
from dataclasses import dataclass
from pathlib import Path

from storage.settings import Settings

log = logging.getLogger(__name__)
REGISTERED_MODEL = "host"
CHAMPION = "champion"
CHECKPOINT_ARTIFACT = "model.pt"


@dataclass(frozen=True)
class ModelChoice:
    """A checkpoint on local disk and the version string recorded with every run that used it."""

    path: Path
    version: str


def file_version(path: Path) -> str:
    """``file:<name>@<sha256 prefix>``: a changed file is a new version (so caches see it)."""
    st = Path(path).stat()
    return _file_version(str(Path(path).resolve()), st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=16)
def _file_version(path: str, mtime_ns: int, size: int) -> str:
    """Hashed once per file state: a batch asks for the same checkpoint once per capture."""
    path = Path(path)
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return f"file:{path.name}@{digest.hexdigest()[:12]}"


def _client(settings: Settings):
    from mlflow.tracking import MlflowClient

    settings.home.mkdir(parents=True, exist_ok=True)
    uri = settings.effective_mlflow_uri
    return MlflowClient(tracking_uri=uri, registry_uri=uri)


def champion(settings: Settings) -> ModelChoice | None:
    """The registry's champion as a local checkpoint, or None when the registry has none."""
    from mlflow.exceptions import MlflowException

    client = _client(settings)
    try:
        version = client.get_model_version_by_alias(REGISTERED_MODEL, CHAMPION)
    except MlflowException:
        return None
    local = settings.home / "models" / f"{REGISTERED_MODEL}-v{version.version}.pt"
    if not local.is_file():
        import mlflow.artifacts

        tmp = local.parent / f".tmp-{local.name}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        fetched = Path(mlflow.artifacts.download_artifacts(artifact_uri=f"{version.source.rstrip('/')}/{CHECKPOINT_ARTIFACT}",
                                                           dst_path=str(tmp), tracking_uri=settings.effective_mlflow_uri))
        fetched.replace(local)
        shutil.rmtree(tmp, ignore_errors=True)
    return ModelChoice(local, f"registry:{REGISTERED_MODEL}/{version.version}")


def register_candidate(settings: Settings, run_id: str, artifact_uri: str, tags: dict[str, str]) -> str:
    """A new version of ``host`` from an MLflow run whose artifacts hold ``model.pt``; its number."""
    from mlflow.exceptions import MlflowException

    client = _client(settings)
    try:
        client.get_registered_model(REGISTERED_MODEL)
    except MlflowException:
        client.create_registered_model(REGISTERED_MODEL, description="HOST checkpoints: the champion is what "
                                       "the processing flows load (models:/host@champion).")
    version = client.create_model_version(REGISTERED_MODEL, source=artifact_uri.rstrip("/"), run_id=run_id,
                                          tags={k: str(v) for k, v in tags.items()})
    return str(version.version)


def tag_version(settings: Settings, version: str, tags: dict[str, str]) -> None:
    client = _client(settings)
    for key, value in tags.items():
        client.set_model_version_tag(REGISTERED_MODEL, version, key, str(value))


def promote(settings: Settings, version: str) -> None:
    """Point ``champion`` at ``version`` (processing flows pick it up on their next capture)."""
    _client(settings).set_registered_model_alias(REGISTERED_MODEL, CHAMPION, version)


def model_versions(settings: Settings) -> list[dict[str, str]]:
    """Every registered version with its tags and aliases, oldest first (for reports and tests)."""
    from mlflow.exceptions import MlflowException

    client = _client(settings)
    try:
        versions = client.search_model_versions(f"name='{REGISTERED_MODEL}'")
    except MlflowException:
        return []
    rows = []
    for found in versions:  # search results carry no aliases; a version lookup does
        v = client.get_model_version(REGISTERED_MODEL, found.version)
        rows.append({"version": str(v.version), "run_id": v.run_id or "", "aliases": ",".join(v.aliases or []),
                     **(v.tags or {})})
    return sorted(rows, key=lambda row: int(row["version"]))


__all__ = ["ModelChoice", "champion", "file_version", "register_candidate", "tag_version", "promote",
           "model_versions", "REGISTERED_MODEL", "CHAMPION"]
