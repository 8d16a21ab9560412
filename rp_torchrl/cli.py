"""``train.py --help``: each config group's options with one line each, and the allowed values of the
main fields, built from ``conf/`` and from the constants the code checks against (so it cannot go stale).

Hydra renders the text through its help template (``hydra.help.template`` in ``conf/config.yaml``), which
calls the ``rp_torchrl_help`` resolver registered here.
"""

from __future__ import annotations

import re
from pathlib import Path

from omegaconf import OmegaConf

from .evaluation.protocol import MODES, SCORE_EPISODES
from .run import DEVICES, LOGGER_BACKENDS
from .training import TRAINING_TARGETS

CONF = Path(__file__).resolve().parents[1] / "conf"
WIDTH = 88  # of an option's line, after its 30 columns


def option_line(path: Path) -> str:
    """The first sentence of a config file's leading comment (Hydra's ``# @package`` lines skipped)."""
    words = []
    for line in path.read_text().splitlines():
        text = line.strip()
        if not text.startswith("#") or text.startswith("# @package"):
            if words or (text and not text.startswith("#")):
                break
            continue
        words.append(text.lstrip("#").strip())
    sentence = re.split(r"(?<!e\.g)(?<!i\.e)\.\s", " ".join(words))[0].rstrip(".")
    return sentence if len(sentence) <= WIDTH else sentence[: WIDTH - 3].rstrip() + "..."


def groups_text(conf: Path = CONF) -> str:
    """``group=option   what it is``, one line per option, groups in alphabetical order."""
    lines = []
    for group in sorted(p for p in conf.iterdir() if p.is_dir() and p.name != "hydra"):
        lines.append(f"{group.name}:")
        for option in sorted(group.glob("*.yaml")):
            lines.append(f"  {group.name + '=' + option.stem:<26} {option_line(option)}")
    return "\n".join(lines)


def fields_text() -> str:
    """The main fields with their allowed values (the tuples the checks use)."""
    def one_of(values) -> str:
        return " | ".join(str(v) for v in values if v != "")

    rows = [
        ("eval.mode", one_of(MODES)),
        ("eval.score_episodes", one_of(SCORE_EPISODES) + " | a list of episodes, e.g. [1,10,100]"),
        ("eval.shard", "null | I/N (1 <= I <= N <= number of test types)"),
        ("eval.type_step", "a step that divides 2: 0.1 (the paper's 441 types), 0.25, 0.5, 1, 2"),
        ("algo.train.target", one_of(TRAINING_TARGETS) + "   (algo=adaptdqn)"),
        ("device", one_of(DEVICES) + " (or cuda:N)"),
        ("logger.backend", one_of(LOGGER_BACKENDS) + " (or logger=none)"),
        ("threads", "null | an integer >= 1 (torch CPU threads; 1 is fastest on a busy machine)"),
        ("resume", "false | true (continue the killed run in hydra.run.dir / hydra.sweep.dir)"),
        ("rerun", "false | true (run again a job that finished with this config)"),
    ]
    return "\n".join(f"  {key:<26} {allowed}" for key, allowed in rows)


def help_text() -> str:
    return (f"== Config groups (group=option) ==\n{groups_text()}\n\n"
            f"== Main fields and their allowed values (key=value) ==\n{fields_text()}")


def register_help() -> None:
    """Register the ``rp_torchrl_help`` resolver that ``conf/config.yaml``'s help template calls."""
    if not OmegaConf.has_resolver("rp_torchrl_help"):
        OmegaConf.register_new_resolver("rp_torchrl_help", help_text)
