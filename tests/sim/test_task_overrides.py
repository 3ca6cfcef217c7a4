"""`make_env(task, **{"task.FIELD": value})` rebuilds the scene from the task's own dataclass fields."""

import pytest

from unitac_jax.config import ConfigError
from unitac_jax.sim import make_env


def test_task_field_override_reaches_the_built_scene():
    base = make_env("insert_usb", tactile=False, cameras=False)
    deeper = make_env("insert_usb", tactile=False, cameras=False, **{"task.socket_depth": "0.015"})
    assert deeper.task.socket_depth == 0.015 and base.task.socket_depth == 0.012
    mouth = lambda e: e.mj_model.site_pos[e.mj_model.site("usb_mouth").id][2]
    assert mouth(deeper) - mouth(base) == pytest.approx(0.003)


def test_bad_task_overrides_name_the_field_and_the_fix():
    with pytest.raises(ConfigError, match="'task.socket_depth'"):
        make_env("insert_usb", **{"task.socket_dept": 0.015})
    with pytest.raises(ConfigError, match="task.socket_depth: cannot read"):
        make_env("insert_usb", **{"task.socket_depth": "deep"})
    with pytest.raises(ConfigError, match="no field 'name'"):
        make_env("insert_usb", **{"task.name": "other"})
