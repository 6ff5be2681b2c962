"""The live deployment file (``robot-estimate.toml``): a typed model, versioned, one-line errors."""

from __future__ import annotations

import pytest

from joint_calib.errors import UserError
from joint_calib.live.plan import DEPLOYMENT_VERSION, Deployment, read_deployment


def write(tmp_path, text: str):
    path = tmp_path / "robot-estimate.toml"
    path.write_text(text)
    return path


def test_a_file_without_a_version_reads_as_the_current_one(tmp_path):
    dep = read_deployment(write(tmp_path, '[[joint]]\nmodel = "models/head"\n'))
    assert isinstance(dep, Deployment)
    assert dep.version == DEPLOYMENT_VERSION == 1
    assert dep.joint[0].model == "models/head" and dep.joint[0].rig is None
    assert dep.publish.rosbridge is None and dep.publish.topics == {}


def test_every_table_reads_into_typed_fields(tmp_path):
    dep = read_deployment(
        write(
            tmp_path,
            "version = 1\nwatchdog_s = 0.2\n"
            '[publish]\nrosbridge = "robot.local:9090"\ntopics = { lstm = "/estimates" }\n'
            '[[joint]]\nrig = "rigs/head.toml"\nmodel = "m"\nwatchdog_s = 0.3\n'
            'calibration = "cal/head.json"\n',
        )
    )
    assert dep.watchdog_s == 0.2 and dep.publish.topics == {"lstm": "/estimates"}
    j = dep.joint[0]
    assert (j.rig, j.watchdog_s, j.calibration) == ("rigs/head.toml", 0.3, "cal/head.json")


@pytest.mark.parametrize(
    ("text", "key", "says"),
    [
        ('version = 2\n[[joint]]\nmodel = "m"\n', "version", "upgrade joint-calib"),
        ('version = "1"\n[[joint]]\nmodel = "m"\n', "version", "integer"),
        ('[[joint]]\nmodel = "m"\nrigg = "x"\n', "joint[0].rigg", "unknown key"),
        ('[publish]\nport = 1\n[[joint]]\nmodel = "m"\n', "publish.port", "unknown key"),
        ('watchdog_s = 0\n[[joint]]\nmodel = "m"\n', "watchdog_s", "greater than 0"),
        ("watchdog_s = 0.2\n", "joint", "missing"),
    ],
)
def test_a_bad_file_is_one_line_naming_the_file_and_the_key(tmp_path, text, key, says):
    path = write(tmp_path, text)
    with pytest.raises(UserError) as err:
        read_deployment(path)
    line = str(err.value)
    assert "\n" not in line and str(path) in line
    assert f"{key}:" in line and says in line, line
