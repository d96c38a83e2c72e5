"""The stages as library functions: each reads its inputs from the store and writes its
outputs to it. Without explicit ids a stage takes everything the previous stage made
that it has not processed yet, so a second call does nothing new."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

from gamps_cli.domains import Domain, check_positive, data_rng, get_domain
from gamps_cli.errors import InvalidValueError, MismatchError
from gamps_cli.train import iteration_generator
from gamps_cli.domains.gridworld import GridworldEffectModel
from gamps_cli.store import DatasetRow, EvaluationRow, ModelRow, Store
from gamps_cli.weighting import check_weighting, transition_weights

Progress = Callable[[str], None]


def _noop(_: str) -> None:
    pass


@dataclass(frozen=True)
class Made:
    """A row a stage made (``created``) or found already done."""

    kind: str
    id: int
    created: bool
    summary: dict

    def as_dict(self) -> dict:
        return {"kind": self.kind, "id": self.id, "created": self.created, **self.summary}


def collect(
    store: Store, domain: Domain, *, n: int, seeds: Iterable[int], n_validation: int, policy_seed: int = 0,
    advance: Progress = _noop,
) -> list[Made]:
    """Training (and validation) datasets of ``domain`` for every seed; existing ones are reused."""
    check_positive("--n", n)
    if n_validation < 0:
        raise InvalidValueError(f"--validation must be >= 0, got {n_validation}")
    policy = domain.behaviour_policy(policy_seed)
    out: list[Made] = []
    for seed in seeds:
        if seed < 0:
            raise InvalidValueError(f"--seed must be >= 0, got {seed}")
        train = _collect_one(store, domain, policy, n, seed, "train", policy_seed, None, out)
        if n_validation:
            _collect_one(store, domain, policy, n_validation, seed, "validation", policy_seed, train.id, out)
        advance(f"seed {seed}")
    return out


def _collect_one(store, domain, policy, n, seed, role, policy_seed, train_id, out) -> DatasetRow:
    row = store.find_dataset(domain.env_id, n, seed, role, policy_seed, train_id)
    created = row is None
    if not created and not store.artifact_ok(row):
        # The file is missing or corrupt: the data are a function of the seed, so make them again.
        store.restore_artifact(row, store.dataset_bytes(domain.collect(policy, n, data_rng(seed, role))))
    if created:
        batch = domain.collect(policy, n, data_rng(seed, role))
        config = {"env": domain.env_id, "n": n, "seed": seed, "role": role, "policy_seed": policy_seed,
                  "behaviour_policy": "default", "horizon": domain.horizon}
        # created is False when another process stored the same dataset meanwhile (its rows are equal)
        row, created = store.get_or_add_dataset(batch, env_id=domain.env_id, seed=seed, role=role, policy_seed=policy_seed,
                                                train_id=train_id, config=config)
    out.append(Made("dataset", row.id, created, {"env": row.env_id, "role": role, "seed": seed,
                                                  "n_trajectories": row.n_trajectories, "n_transitions": row.n_transitions}))
    return row


def select_datasets(store: Store, ids: list[int] | None, env: str | None = None) -> list[DatasetRow]:
    """The training datasets named by ``ids`` (checked against ``env``), or all of ``env``."""
    domain = get_domain(env) if env else None
    if ids:
        rows = [store.get_dataset(i) for i in ids]
        for r in rows:
            if domain and r.env_id != domain.env_id:
                raise MismatchError(f"dataset {r.id} is of env {r.env_id}, not {domain.env_id}: pick a dataset of that env or drop --env")
            if r.role != "train":
                raise MismatchError(f"dataset {r.id} is a validation set: fit models on training datasets (its training set is {r.train_id})")
        return rows
    return store.datasets(env_id=domain.env_id if domain else None, role="train")


def fit_models(
    store: Store, datasets: list[DatasetRow], *, weighting: str, q: float, settings: dict | None = None,
    advance: Progress = _noop,
) -> list[Made]:
    """Fit one model per dataset at the behaviour policy (rho = 1); existing fits (same
    weighting, q and model-fit settings, e.g. ``model_fit = "adam"``) are reused."""
    check_weighting(weighting)
    out: list[Made] = []
    for ds in datasets:
        domain = get_domain(ds.env_id)
        fit_settings = domain.model_settings(settings)
        row = store.find_model(ds.id, weighting, q, fit_settings)
        created = row is None
        if not created and not store.artifact_ok(row):
            store.delete_model(row.id, missing_ok=True)  # its file is missing or corrupt: fit it again
            row, created = None, True
        if created:
            batch = store.load_dataset(ds)
            policy = domain.behaviour_policy(ds.policy_seed)
            w = transition_weights(weighting, policy, batch, domain.gamma, q)
            model = domain.make_model(settings)
            fit = model.fit(batch, w)
            optimiser = (("em+slsqp" if model.fit_method == "exact" else "adam") if isinstance(model, GridworldEffectModel)
                         else "adam+lbfgs")
            config = {"weighting": weighting, "q": q, "policy": "behaviour", "policy_seed": ds.policy_seed,
                      "optimiser": optimiser, "converged": fit.converged, **fit_settings}
            # created is False when another process stored this fit meanwhile
            row, created = store.get_or_add_model(dataset=ds, kind=model.kind, weighting=weighting, q=q,
                                                  state=model.state_dict(), fit_loss=fit.loss,
                                                  fit_iterations=fit.iterations, config=config, fit_settings=fit_settings)
        out.append(Made("model", row.id, created, {"dataset_id": ds.id, "weighting": weighting, "q": q,
                                                    "fit_loss": row.fit_loss}))
        advance(f"dataset {ds.id}")
    return out


def select_models(store: Store, ids: list[int] | None) -> list[ModelRow]:
    if ids:
        return [store.get_model(i) for i in ids]
    return store.models()


def evaluate_models(store: Store, models: list[ModelRow], *, force: bool = False, settings: dict | None = None,
                    advance: Progress = _noop) -> list[Made]:
    """Table 1 metrics for each model (reused when already evaluated, unless ``force``);
    ``settings`` override the domain's evaluation settings (e.g. ``oracle_transitions``)."""
    out: list[Made] = []
    for mo in models:
        ev = None if force else store.evaluation_for(mo.id)
        created = ev is None
        if created:
            ev = _evaluate_one(store, mo, settings or {})
        out.append(Made("evaluation", ev.id, created, {"model_id": mo.id, "weighting": mo.weighting, **ev.metrics}))
        advance(f"model {mo.id}")
    return out


def _evaluate_one(store: Store, mo: ModelRow, settings: dict) -> EvaluationRow:
    domain = get_domain(mo.env_id)
    ds = store.get_dataset(mo.dataset_id)
    model = domain.make_model(mo.config)
    model.load_state_dict(store.load_model_state(mo))
    train = store.load_dataset(ds)
    val_row = store.validation_for(ds.id)
    validation = store.load_dataset(val_row) if val_row else None
    policy = domain.behaviour_policy(ds.policy_seed)
    metrics, about = domain.evaluation_metrics(policy, model, train, validation, q=mo.q,
                                               generator=iteration_generator(ds.seed, 0, 2), settings=settings)
    config = {"policy": "behaviour", "policy_seed": ds.policy_seed, "validation": val_row.id if val_row else None,
              **about}
    return store.add_evaluation(model=mo, validation_id=val_row.id if val_row else None, metrics=metrics, config=config)
