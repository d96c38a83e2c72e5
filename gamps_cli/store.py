"""The results store: a database through SQLAlchemy 2 and the artifact files beside it.

- Database: ``sqlite:///<home>/gamps.db`` unless another SQLAlchemy URL is given; tables
  ``datasets``, ``models``, ``evaluations``, ``runs``, ``iterations`` and ``gamps_meta``
  (the schema version). Every row carries its config (JSON), seed, code version,
  package versions and creation time.
- Artifacts under ``<home>``: datasets as Parquet (``datasets/``), fitted models as
  torch files (``models/``), checkpoints (``checkpoints/``). Each is written to a
  temporary file and renamed into place (never half-written); its sha256 is kept in the
  database and checked when the file is read back.
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import io
import json
import os
import platform
import subprocess
import tempfile
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import sqlalchemy as sa
import torch
from sqlalchemy import JSON, ForeignKey, String, event
from sqlalchemy.exc import DatabaseError, OperationalError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

import gamps_cli
from gamps_cli.data import TrajectoryBatch
from gamps_cli.errors import CorruptArtifactError, NotFoundError, SchemaError

SCHEMA_VERSION = 3
"""Version of the tables; older stores are upgraded in place by :data:`MIGRATIONS`."""
DEFAULT_HOME = "gamps-results"
DB_FILENAME = "gamps.db"


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc).replace(tzinfo=None)


@functools.cache
def code_version() -> str:
    """``git describe`` of the checkout the code runs from (``-dirty`` if modified), else
    the package version."""
    root = Path(gamps_cli.__file__).resolve().parents[1]
    try:
        out = subprocess.run(
            ["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True, text=True, timeout=5, check=True,
        )
        return f"{gamps_cli.__version__}+{out.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        return gamps_cli.__version__


@functools.cache
def package_versions() -> dict[str, str]:
    pkgs = ("torch", "numpy", "gymnasium", "mujoco", "pandas", "pyarrow", "sqlalchemy", "scipy")
    out = {"python": platform.python_version()}
    for p in pkgs:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            pass
    return out


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON}


class Provenance:
    """Columns every result row carries."""

    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    seed: Mapped[int | None]
    code_version: Mapped[str] = mapped_column(String(80), default=code_version)
    package_versions: Mapped[dict[str, Any]] = mapped_column(default=package_versions)
    host: Mapped[str | None] = mapped_column(String(255), default=platform.node)  # schema 3
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Meta(Base):
    __tablename__ = "gamps_meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(256))


class DatasetRow(Provenance, Base):
    __tablename__ = "datasets"
    # A validation set belongs to one training set (train_id); training sets have none.
    __table_args__ = (sa.UniqueConstraint("env_id", "n_trajectories", "seed", "role", "policy_seed", "train_id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    env_id: Mapped[str] = mapped_column(String(80), index=True)
    role: Mapped[str] = mapped_column(String(16))  # train | validation
    n_trajectories: Mapped[int]
    n_transitions: Mapped[int] = mapped_column(default=0)
    policy_seed: Mapped[int]
    train_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id"))  # validation -> its training set
    path: Mapped[str] = mapped_column(String(512), default="")
    sha256: Mapped[str] = mapped_column(String(64), default="")


class ModelRow(Provenance, Base):
    __tablename__ = "models"
    id: Mapped[int] = mapped_column(primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id"), index=True)
    env_id: Mapped[str] = mapped_column(String(80))
    kind: Mapped[str] = mapped_column(String(40))
    weighting: Mapped[str] = mapped_column(String(16))
    q: Mapped[float]
    fit_loss: Mapped[float]
    fit_iterations: Mapped[int]
    path: Mapped[str] = mapped_column(String(512), default="")
    sha256: Mapped[str] = mapped_column(String(64), default="")


class EvaluationRow(Provenance, Base):
    __tablename__ = "evaluations"
    id: Mapped[int] = mapped_column(primary_key=True)
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id"), index=True)
    validation_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id"))
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)


class RunRow(Provenance, Base):
    __tablename__ = "runs"
    id: Mapped[int] = mapped_column(primary_key=True)
    algo: Mapped[str] = mapped_column(String(16))
    env_id: Mapped[str] = mapped_column(String(80))
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id"))
    config_hash: Mapped[str] = mapped_column(String(64), index=True)
    experiment: Mapped[str | None] = mapped_column(String(80))
    status: Mapped[str] = mapped_column(String(16), default="running")  # running|finished|failed|interrupted
    reason: Mapped[str | None] = mapped_column(String(1024))
    iterations_done: Mapped[int] = mapped_column(default=0)
    checkpoint: Mapped[bytes | None] = mapped_column(sa.LargeBinary)  # torch.save of the loop state, written with its iteration
    finished_at: Mapped[dt.datetime | None]


class IterationRow(Base):
    __tablename__ = "iterations"
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    k: Mapped[int] = mapped_column(primary_key=True)
    ret: Mapped[float | None]
    grad_norm: Mapped[float | None]
    ess: Mapped[float | None]
    fit_loss: Mapped[float | None]
    times: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON, default=dict)  # schema 2: further per-iteration metrics (bounds, ...)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


def _migrate_1_to_2(conn) -> None:
    """Schema 2 adds ``iterations.metrics`` (JSON, per-iteration metrics such as the
    Theorem 3.1 bound terms along a run)."""
    conn.execute(sa.text("ALTER TABLE iterations ADD COLUMN metrics JSON"))


def _migrate_2_to_3(conn) -> None:
    """Schema 3 records the host that made every result row (``host``; NULL on older rows)."""
    for table in ("datasets", "models", "evaluations", "runs"):
        conn.execute(sa.text(f"ALTER TABLE {table} ADD COLUMN host VARCHAR(255)"))


MIGRATIONS = {1: _migrate_1_to_2, 2: _migrate_2_to_3}
"""``MIGRATIONS[v]`` upgrades a store of schema ``v`` to ``v + 1`` (named, versioned, each in one transaction)."""


def fitted_with(model: ModelRow, fit_settings: dict[str, Any] | None) -> bool:
    """Whether the model was fitted with these model-fit settings (a row without the key
    ``model_fit`` was fitted exactly, as every model was before the setting existed)."""
    have = {"model_fit": "exact", **model.config}
    return all(have.get(k) == v for k, v in (fit_settings or {}).items())


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@functools.cache
def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> str:
    """Write ``data`` to ``path`` through a temporary file and a rename; returns its sha256."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # as a plain open() would (mkstemp makes it 0600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return hashlib.sha256(data).hexdigest()


def resolve_location(db: str | None = None, home: str | os.PathLike | None = None) -> tuple[str, Path]:
    """The database URL and artifact directory: explicit arguments, then ``GAMPS_DB`` /
    ``GAMPS_HOME``, then ``./gamps-results/``."""
    home_path = Path(home or os.environ.get("GAMPS_HOME") or DEFAULT_HOME)
    url = db or os.environ.get("GAMPS_DB") or f"sqlite:///{home_path / DB_FILENAME}"
    return url, home_path


class Store:
    """The results database and artifact directory of one installation."""

    def __init__(self, url: str, home: Path) -> None:
        self.url, self.home = url, Path(home)
        try:
            self.home.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SchemaError(f"cannot use {str(self.home)!r} as the artifact directory ({e.strerror}): pass --home DIR (or GAMPS_HOME) naming a writable directory") from None
        try:
            self.engine = sa.create_engine(url)
        except (sa.exc.ArgumentError, ImportError, ValueError) as e:
            raise SchemaError(f"cannot open database URL {url!r}: {e}; give a SQLAlchemy URL such as sqlite:///gamps.db") from None
        if self.engine.dialect.name == "sqlite":
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._check_schema()

    @classmethod
    def open(cls, db: str | None = None, home: str | os.PathLike | None = None) -> "Store":
        url, home_path = resolve_location(db, home)
        return cls(url, home_path)

    # -- schema ---------------------------------------------------------------
    def _check_schema(self) -> None:
        try:
            names = set(sa.inspect(self.engine).get_table_names())
        except (DatabaseError, OperationalError) as e:
            msg = str(getattr(e, "orig", e)).splitlines()[0]
            raise SchemaError(f"database {self.url!r} cannot be read ({msg}): point --db/GAMPS_DB at a gamps store or a new file") from None
        ours = set(Base.metadata.tables)
        if not names:
            Base.metadata.create_all(self.engine)
            with self.session() as s:
                s.add(Meta(key="schema_version", value=str(SCHEMA_VERSION)))
            return
        if "gamps_meta" not in names:
            raise SchemaError(
                f"database {self.url!r} is not a gamps store (it has tables {sorted(names)[:5]}): use a new --db path"
            )
        with self.session() as s:
            row = s.get(Meta, "schema_version")
        raw = row.value if row else None
        version = int(raw) if raw is not None and raw.isdigit() else raw
        if isinstance(version, int) and version < SCHEMA_VERSION and all(v in MIGRATIONS for v in range(version, SCHEMA_VERSION)):
            self._migrate(version)
            version = SCHEMA_VERSION
        if version != SCHEMA_VERSION:
            raise SchemaError(
                f"database {self.url!r} has schema version {version!r}, this gamps expects {SCHEMA_VERSION}: "
                "use a store made by this version (a new --db path) or the matching gamps release"
            )
        if not ours <= names:
            raise SchemaError(
                f"database {self.url!r} lacks the tables {', '.join(sorted(ours - names))}: it is damaged; "
                "restore it from a copy or start a new store (a new --db path)"
            )

    def _migrate(self, version: int) -> None:
        """Upgrade an older store step by step; each step and its version bump commit together."""
        for v in range(version, SCHEMA_VERSION):
            with self.engine.begin() as conn:
                MIGRATIONS[v](conn)
                conn.execute(sa.update(Meta.__table__).where(Meta.__table__.c.key == "schema_version").values(value=str(v + 1)))

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A transaction: committed on success, rolled back on any error."""
        with self._sessions() as s:
            with s.begin():
                yield s

    # -- artifacts ------------------------------------------------------------
    def artifact_path(self, rel: str) -> Path:
        return self.home / rel

    def _checked_bytes(self, rel: str, sha: str, what: str) -> bytes:
        path = self.artifact_path(rel)
        try:
            data = path.read_bytes()
        except OSError:
            raise CorruptArtifactError(f"{what} file {path} is missing: rerun the stage that made it (or restore the file)") from None
        if hashlib.sha256(data).hexdigest() != sha:
            raise CorruptArtifactError(f"{what} file {path} fails its sha256 check (modified or corrupt): delete it and rerun the stage that made it")
        return data

    # -- datasets -------------------------------------------------------------
    def find_dataset(self, env_id: str, n: int, seed: int, role: str, policy_seed: int,
                     train_id: int | None = None) -> DatasetRow | None:
        """The dataset with these settings (a validation set: the one of training set ``train_id``)."""
        q = sa.select(DatasetRow).where(
            DatasetRow.env_id == env_id, DatasetRow.n_trajectories == n, DatasetRow.seed == seed,
            DatasetRow.role == role, DatasetRow.policy_seed == policy_seed,
        )
        if role == "validation":
            q = q.where(DatasetRow.train_id == train_id)
        with self.session() as s:
            return s.scalars(q.order_by(DatasetRow.id)).first()

    def add_dataset(
        self, batch: TrajectoryBatch, *, env_id: str, seed: int, role: str, policy_seed: int,
        train_id: int | None = None, config: dict[str, Any] | None = None,
    ) -> DatasetRow:
        """Insert the row, write the Parquet file atomically, record its sha256 -- in one
        transaction (a failure leaves neither row nor file)."""
        row = DatasetRow(
            env_id=env_id, role=role, n_trajectories=batch.n_trajectories, n_transitions=batch.n_transitions,
            seed=seed, policy_seed=policy_seed, train_id=train_id, config=config or {},
        )
        short = env_id.split("/")[-1]
        return self._insert_with_artifact(
            row, self.dataset_bytes(batch),
            lambda r: f"datasets/{r.id:06d}-{short}-n{batch.n_trajectories}-seed{seed}-{role}.parquet")

    def _insert_with_artifact(self, row, data: bytes, path_of):
        """Insert ``row``, write ``data`` atomically to ``path_of(row)`` (which may use the
        new id) and record its sha256, in one transaction: a failure leaves neither."""
        with self.session() as s:
            s.add(row)
            s.flush()
            row.path = path_of(row)
            try:
                row.sha256 = atomic_write_bytes(self.artifact_path(row.path), data)
                s.flush()
            except BaseException:
                self.artifact_path(row.path).unlink(missing_ok=True)
                raise
        return row

    def artifact_ok(self, row: DatasetRow | ModelRow) -> bool:
        """Whether the row's file exists and matches its sha256."""
        path = self.artifact_path(row.path)
        return bool(row.path) and path.is_file() and sha256_of(path) == row.sha256

    def restore_artifact(self, row: DatasetRow | ModelRow, data: bytes) -> None:
        """Rewrite a missing or corrupt artifact file with regenerated bytes (and their sha256)."""
        sha = atomic_write_bytes(self.artifact_path(row.path), data)
        with self.session() as s:
            s.execute(sa.update(type(row)).where(type(row).id == row.id).values(sha256=sha))
        row.sha256 = sha

    @staticmethod
    def dataset_bytes(batch: TrajectoryBatch) -> bytes:
        buf = io.BytesIO()
        pq.write_table(pa.Table.from_pandas(batch.to_frame(), preserve_index=False), buf)
        return buf.getvalue()

    @staticmethod
    def model_bytes(state: dict[str, Any]) -> bytes:
        buf = io.BytesIO()
        torch.save(state, buf)
        return buf.getvalue()

    def get_dataset(self, dataset_id: int) -> DatasetRow:
        with self.session() as s:
            row = s.get(DatasetRow, dataset_id)
        if row is None:
            raise NotFoundError(f"no dataset with id {dataset_id}: `gamps ls datasets` lists the ids")
        return row

    def datasets(self, env_id: str | None = None, role: str | None = "train") -> list[DatasetRow]:
        q = sa.select(DatasetRow).order_by(DatasetRow.id)
        if env_id:
            q = q.where(DatasetRow.env_id == env_id)
        if role:
            q = q.where(DatasetRow.role == role)
        with self.session() as s:
            return list(s.scalars(q))

    def validation_for(self, train_id: int, n: int | None = None) -> DatasetRow | None:
        q = sa.select(DatasetRow).where(DatasetRow.train_id == train_id, DatasetRow.role == "validation")
        if n is not None:
            q = q.where(DatasetRow.n_trajectories == n)
        with self.session() as s:
            return s.scalars(q.order_by(DatasetRow.id)).first()

    def load_dataset(self, row: DatasetRow | int) -> TrajectoryBatch:
        """The dataset's batch, after checking its file's sha256."""
        if isinstance(row, int):
            row = self.get_dataset(row)
        data = self._checked_bytes(row.path, row.sha256, f"dataset {row.id}")
        try:
            df = pq.read_table(pa.BufferReader(data)).to_pandas()
        except (pa.ArrowException, OSError) as e:
            raise CorruptArtifactError(f"dataset {row.id} file {self.artifact_path(row.path)} is not readable Parquet ({e}): "
                                       "delete it and rerun the stage that made it") from None
        return TrajectoryBatch.from_frame(df, source=f"dataset {row.id} file {self.artifact_path(row.path)}")

    # -- models ---------------------------------------------------------------
    def add_model(
        self, *, dataset: DatasetRow, kind: str, weighting: str, q: float, state: dict[str, Any],
        fit_loss: float, fit_iterations: int, config: dict[str, Any] | None = None,
    ) -> ModelRow:
        row = ModelRow(
            dataset_id=dataset.id, env_id=dataset.env_id, kind=kind, weighting=weighting, q=q,
            fit_loss=fit_loss, fit_iterations=fit_iterations, seed=dataset.seed, config=config or {},
        )
        return self._insert_with_artifact(row, self.model_bytes(state),
                                          lambda r: f"models/{r.id:06d}-{weighting}-dataset{dataset.id}.pt")

    def delete_model(self, model_id: int) -> None:
        """Remove a model with its evaluations and file."""
        row = self.get_model(model_id)
        with self.session() as s:
            s.execute(sa.delete(EvaluationRow).where(EvaluationRow.model_id == model_id))
            s.execute(sa.delete(ModelRow).where(ModelRow.id == model_id))
        if row.path:
            self.artifact_path(row.path).unlink(missing_ok=True)

    def get_model(self, model_id: int) -> ModelRow:
        with self.session() as s:
            row = s.get(ModelRow, model_id)
        if row is None:
            raise NotFoundError(f"no model with id {model_id}: `gamps ls models` lists the ids")
        return row

    def load_model_state(self, row: ModelRow) -> dict[str, Any]:
        data = self._checked_bytes(row.path, row.sha256, f"model {row.id}")
        try:
            return torch.load(io.BytesIO(data), weights_only=True)
        except Exception as e:  # torch raises several unrelated types on bad input
            raise CorruptArtifactError(f"model {row.id} file {self.artifact_path(row.path)} is unreadable ({type(e).__name__}): delete it and refit") from None

    def models(self, weighting: str | None = None, dataset_ids: list[int] | None = None) -> list[ModelRow]:
        q = sa.select(ModelRow).order_by(ModelRow.id)
        if weighting:
            q = q.where(ModelRow.weighting == weighting)
        if dataset_ids is not None:
            q = q.where(ModelRow.dataset_id.in_(dataset_ids))
        with self.session() as s:
            return list(s.scalars(q))

    def find_model(self, dataset_id: int, weighting: str, q: float, fit_settings: dict[str, Any] | None = None) -> ModelRow | None:
        """The model of this dataset and weighting (and q: the ML weights do not depend on q)
        fitted with ``fit_settings`` (model-fit keys of its config; a row without the key
        ``model_fit`` was fitted exactly, as every model before the setting existed)."""
        query = sa.select(ModelRow).where(ModelRow.dataset_id == dataset_id, ModelRow.weighting == weighting)
        if weighting != "ml":
            query = query.where(ModelRow.q == q)
        with self.session() as s:
            rows = list(s.scalars(query.order_by(ModelRow.id)))
        return next((row for row in rows if fitted_with(row, fit_settings)), None)

    # -- evaluations ----------------------------------------------------------
    def add_evaluation(self, *, model: ModelRow, validation_id: int | None, metrics: dict[str, float], config: dict[str, Any]) -> EvaluationRow:
        """The model's evaluation; it replaces an earlier one of the same model (one per model)."""
        with self.session() as s:
            s.execute(sa.delete(EvaluationRow).where(EvaluationRow.model_id == model.id))
            row = EvaluationRow(model_id=model.id, validation_id=validation_id, metrics=metrics, seed=model.seed, config=config)
            s.add(row)
        return row

    def evaluation_for(self, model_id: int) -> EvaluationRow | None:
        with self.session() as s:
            return s.scalars(sa.select(EvaluationRow).where(EvaluationRow.model_id == model_id)).first()

    def evaluations_frame(self) -> pd.DataFrame:
        """One row per evaluation, joined with its model and dataset."""
        q = (
            sa.select(EvaluationRow, ModelRow, DatasetRow)
            .join(ModelRow, EvaluationRow.model_id == ModelRow.id)
            .join(DatasetRow, ModelRow.dataset_id == DatasetRow.id)
            .order_by(EvaluationRow.id)
        )
        rows = []
        with self.session() as s:
            for ev, mo, ds in s.execute(q):
                rows.append({
                    "evaluation_id": ev.id, "model_id": mo.id, "dataset_id": ds.id, "env_id": ds.env_id,
                    "n_trajectories": ds.n_trajectories, "seed": ds.seed, "policy_seed": ds.policy_seed,
                    "weighting": mo.weighting, "q": mo.q, "model_fit": mo.config.get("model_fit", "exact"),
                    "model_steps": mo.config.get("model_steps"), **ev.metrics,
                })
        return pd.DataFrame(rows)

    # -- runs -------------------------------------------------------------------
    def find_runs(self, config_hash: str, seed: int) -> list[RunRow]:
        with self.session() as s:
            return list(s.scalars(sa.select(RunRow).where(RunRow.config_hash == config_hash, RunRow.seed == seed)
                                  .order_by(RunRow.id)))

    def get_run(self, run_id: int) -> RunRow:
        with self.session() as s:
            row = s.get(RunRow, run_id)
        if row is None:
            raise NotFoundError(f"no run with id {run_id}: `gamps ls runs` lists the ids")
        return row

    def add_run(self, *, algo: str, env_id: str, dataset_id: int, seed: int, config: dict[str, Any],
                config_hash: str, experiment: str | None) -> RunRow:
        with self.session() as s:
            row = RunRow(algo=algo, env_id=env_id, dataset_id=dataset_id, seed=seed, config=config,
                         config_hash=config_hash, experiment=experiment, status="running")
            s.add(row)
        return row

    def delete_run(self, run_id: int) -> None:
        with self.session() as s:
            s.execute(sa.delete(IterationRow).where(IterationRow.run_id == run_id))
            s.execute(sa.delete(RunRow).where(RunRow.id == run_id))

    def record_iteration(self, run_id: int, *, k: int, ret: float, grad_norm: float | None, ess: float | None,
                         fit_loss: float | None, times: dict[str, float], iterations_done: int, checkpoint: bytes,
                         metrics: dict[str, Any] | None = None) -> None:
        """The iteration's row and the run's checkpoint, in one transaction."""
        with self.session() as s:
            s.merge(IterationRow(run_id=run_id, k=k, ret=ret, grad_norm=grad_norm, ess=ess, fit_loss=fit_loss, times=times,
                                 metrics=metrics or {}))
            s.execute(sa.update(RunRow).where(RunRow.id == run_id)
                      .values(iterations_done=iterations_done, checkpoint=checkpoint, status="running"))

    def set_run_status(self, run_id: int, status: str, reason: str | None = None) -> None:
        values: dict[str, Any] = {"status": status, "reason": reason}
        if status in ("finished", "failed"):
            values["finished_at"] = utcnow()
        with self.session() as s:
            s.execute(sa.update(RunRow).where(RunRow.id == run_id).values(**values))

    def runs(self, experiment: str | None = None, status: str | None = None) -> list[RunRow]:
        q = sa.select(RunRow).order_by(RunRow.id)
        if experiment:
            q = q.where(RunRow.experiment == experiment)
        if status:
            q = q.where(RunRow.status == status)
        with self.session() as s:
            return list(s.scalars(q))

    def iterations_frame(self, run_ids: list[int] | None = None) -> pd.DataFrame:
        """One row per recorded iteration, with its run's algo, env, size, seed, status."""
        q = sa.select(IterationRow, RunRow).join(RunRow, IterationRow.run_id == RunRow.id).order_by(IterationRow.run_id, IterationRow.k)
        if run_ids is not None:
            q = q.where(IterationRow.run_id.in_(run_ids))
        rows = []
        with self.session() as s:
            for it, run in s.execute(q):
                rows.append({"run_id": run.id, "algo": run.algo, "env_id": run.env_id, "experiment": run.experiment,
                             "n_trajectories": run.config.get("n_trajectories"), "seed": run.seed, "status": run.status,
                             "k": it.k, "return": it.ret, "grad_norm": it.grad_norm, "ess": it.ess, "fit_loss": it.fit_loss,
                             **{f"time_{k}": v for k, v in (it.times or {}).items()}, **(it.metrics or {})})
        return pd.DataFrame(rows)


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=30000")
    # WAL: readers never block the writer and a commit needs no fsync of the main file;
    # a crash of the process never loses a committed transaction.
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.close()


def to_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, default=str)
