"""How each run of a sweep is named in the report: its ``algo.name``, plus its inference module where that
differs from the one its algo config selects (``adaptpool_0.25 (bayes)``); names made unique where runs
share one (``[seed=1]``, else the folder)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import yaml
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

log = logging.getLogger(__name__)

# What composing a recorded config can raise (each tried on a broken config folder): Hydra's own errors
# (a missing config file or group option, a bad override: HydraException and its subclasses), a YAML
# syntax error in a file, OmegaConf's errors (an interpolation or a type that does not merge), a plain
# ValueError (Hydra's check of a defaults list) and OSError (a file that cannot be read). Anything
# else is a bug and propagates.
COMPOSE_ERRORS = (HydraException, yaml.YAMLError, OmegaConfBaseException, ValueError, OSError)


@dataclass(frozen=True)
class RunName:
    """What a run's Hydra files say it was: its label in the report, its algo and inference module,
    and the overrides of its command line.

    Examples:
        >>> config = OmegaConf.create({"algo": {"name": "adaptpool_1"},
        ...                            "inference": {"_target_": "rp_torchrl.inference.BayesInference"}})
        >>> run_name(Path("0_adaptpool_1"), config, OmegaConf.create())  # no hydra.yaml: nothing says it is unusual
        RunName(label='adaptpool_1', algo='adaptpool_1', inference='BayesInference', overrides=())
        >>> runtime = OmegaConf.create({"hydra": {"runtime": {"choices": {"inference": "bayes"}},
        ...                                       "overrides": {"task": ["inference=bayes"]}}})
        >>> name = run_name(Path("1_adaptpool_1"), config, runtime)  # the command line chose the inference
        >>> name.label, name.inference, name.overrides
        ('adaptpool_1 (bayes)', 'bayes', ('inference=bayes',))
    """

    label: str
    algo: str
    inference: str  # the inference config chosen (e.g. mce_irl, bayes), else its class name
    overrides: tuple[str, ...]


def override_key(override: str) -> str:
    """The config key an override sets (``+eval.shard=1/2`` -> ``eval.shard``)."""
    return override.split("=", 1)[0].lstrip("+~")


def run_name(folder: Path, config: DictConfig, runtime: DictConfig) -> RunName:
    """The name of the run in ``folder`` from its ``.hydra/config.yaml`` (``config``) and ``.hydra/hydra.yaml``
    (``runtime``, empty where absent)."""
    # Resolve only what is read: algo.name interpolates (adaptpool_${.eps}), other keys may need env vars.
    algo = str(OmegaConf.select(config, "algo.name", default=folder.name))
    inference_target = OmegaConf.select(config, "inference._target_", default=None)
    choices = OmegaConf.select(runtime, "hydra.runtime.choices", default=None) or {}
    overrides = tuple(OmegaConf.select(runtime, "hydra.overrides.task", default=None) or ())
    inference = str(choices.get("inference") or (inference_target or "none").rsplit(".", 1)[-1])
    unusual = _inference_is_unusual(runtime, algo_choice=choices.get("algo"), inference_target=inference_target,
                                    overrides=overrides)
    return RunName(label=f"{algo} ({inference})" if unusual else algo, algo=algo, inference=inference,
                   overrides=overrides)


def _inference_is_unusual(runtime: DictConfig, *, algo_choice: str | None, inference_target: str | None,
                          overrides: tuple[str, ...]) -> bool:
    """Whether the run's inference module differs from the one its algo config selects by default.

    The default is found by composing the run's own config (its config folder, as Hydra recorded it)
    with only ``algo=<choice>``; where that is not possible (folder moved, config broken), a run
    counts as unusual when its command line chose the inference."""
    usual = None
    if algo_choice:
        sources = OmegaConf.select(runtime, "hydra.runtime.config_sources", default=[]) or []
        main_dirs = [s.path for s in sources if s.provider == "main" and s.schema == "file"]
        config_name = OmegaConf.select(runtime, "hydra.job.config_name", default="config")
        if main_dirs and Path(main_dirs[0]).is_dir():
            usual = _usual_inference_target(str(Path(main_dirs[0]).resolve()), config_name, algo_choice)
    if usual is not None:
        return inference_target != usual
    return any(override_key(o) == "inference" for o in overrides)


@cache
def _usual_inference_target(config_dir: str, config_name: str, algo_choice: str) -> str | None:
    """``inference._target_`` of ``config_name`` composed with ``algo=<algo_choice>``, or None."""
    if GlobalHydra.instance().is_initialized():  # inside a Hydra app: composing again would clash
        return None
    try:
        with initialize_config_dir(config_dir=config_dir, version_base="1.3", job_name="report"):
            composed = compose(config_name=config_name, overrides=[f"algo={algo_choice}"])
        return OmegaConf.select(composed, "inference._target_", default=None)
    except COMPOSE_ERRORS as error:  # a config edited or broken since the run: label by the command line
        log.warning("could not compose %s/%s with algo=%s (%s: %s); labelling by the command line instead",
                    config_dir, config_name, algo_choice, type(error).__name__, error)
        return None


def unique_labels(labels: list[str], overrides: list[tuple[str, ...]], folders: list[str]) -> list[str]:
    """``labels`` made unique where runs share one: by the overrides that tell them apart (``[seed=1]``),
    else by their ``folders`` (relative to the sweep)."""
    unique = list(labels)
    for label in set(labels):
        same = [i for i, other in enumerate(labels) if other == label]
        if len(same) < 2:
            continue
        common = set.intersection(*(set(overrides[i]) for i in same))
        for i in same:
            distinct = [o for o in overrides[i] if o not in common]
            unique[i] = f"{label} [{', '.join(distinct) or folders[i]}]"
    if len(set(unique)) < len(unique):  # overrides alone did not separate them: fall back to folders
        unique = [f"{label} [{folder}]" for label, folder in zip(labels, folders)]
    return unique
