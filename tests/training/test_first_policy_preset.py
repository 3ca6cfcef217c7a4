"""The `first-policy` preset (the README's first command) is what docs/TRAINING.md says it is.

docs/TRAINING.md's "The first policy" section holds a table of the fields the preset sets, `| `field` | `value` |
...`; the measured success and CPU time in the docs hold only for those values, so a preset edited without its
table (or the other way round) fails here. No training runs.
"""

from __future__ import annotations

import os
import re

from unitac_jax import config as config_lib
from unitac_jax.training.config import TrainConfig, get_preset

DOCS = os.path.join(os.path.dirname(__file__), "..", "..", "docs", "TRAINING.md")
SECTION = "## The first policy"


def _docs_table() -> dict[str, str]:
    """{dotted field: value text} from the table of the first-policy section of docs/TRAINING.md."""
    with open(DOCS) as f:
        text = f.read()
    assert SECTION in text, f"docs/TRAINING.md has no {SECTION!r} section"
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `([a-z0-9_.]+)` \| `([^`]*)` \|", section, flags=re.M)
    assert rows, "the first-policy section has no `| `field` | `value` |` rows"
    return dict(rows)


def _field(cfg_dict: dict, dotted: str):
    node = cfg_dict
    for part in dotted.split("."):
        assert isinstance(node, dict) and part in node, f"docs/TRAINING.md names {dotted!r}, which is no config field"
        node = node[part]
    return node


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _as_text(value) -> str:
    """A field's value as the CLI writes it (--key=value): tuples joined by commas, booleans lower case."""
    if isinstance(value, (list, tuple)):
        return ",".join(_as_text(v) for v in value)
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def test_the_first_policy_preset_resolves_and_sets_the_fields_its_docs_table_lists():
    cfg = config_lib.apply_overrides(get_preset("first-policy"), [])  # validate() runs: profiles, per-task options
    as_dict = config_lib.to_dict(cfg)
    table = _docs_table()
    for dotted, value in table.items():
        got = _field(as_dict, dotted)
        # numbers compare as numbers (the docs may write 1e-3 for 0.001)
        if isinstance(got, (int, float)) and not isinstance(got, bool):
            assert float(value) == float(got), f"{dotted}: the preset has {got!r}, docs/TRAINING.md says {value!r}"
        else:
            assert _as_text(got) == value, f"{dotted}: the preset has {got!r}, docs/TRAINING.md says {value!r}"
    # every field the preset changes from the defaults is in the table, so the docs name the whole preset
    defaults = _flat(config_lib.to_dict(TrainConfig()))
    changed = {k for k, v in _flat(as_dict).items() if v != defaults.get(k)} - {"name", "run_dir"}
    assert changed <= set(table), (
        f"fields the preset sets that docs/TRAINING.md's table leaves out: {changed - set(table)}"
    )


def test_the_first_policy_runs_every_stage_and_evaluates_enough_scenes_clean_and_pushed():
    cfg = get_preset("first-policy")
    assert cfg.name == "first-policy" and cfg.run_dir == "runs/first-policy"
    assert cfg.stages == ("synth", "vmae", "stage1", "stage2", "eval", "export")  # end to end, as the README says
    assert cfg.eval.episodes_per_task >= 32  # a success rate over 32 scenes, not a handful
    assert cfg.eval.conditions == ("clean", "default")  # the table shows clean and pushed
    # the task's own randomisation: the preset fixes no scene parameter
    assert not cfg.data.task_params and not cfg.data.expert_params and not cfg.data.executor_params


def test_the_quickstart_stays_the_smoke_sized_defaults_the_tests_start_from():
    # the suite's pipeline tests override the quickstart's sizes but not its cadence or task; they assume these
    assert get_preset("quickstart") == TrainConfig()
