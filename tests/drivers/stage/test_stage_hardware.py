"""Opt-in checks on a real stage: ``pytest tests/drivers/stage --stage-port /dev/ttyUSB0``.

Read-only (identify, status, position): nothing moves. The protocol and model
come from ``LABRIG_STAGE_PROTOCOL`` (apt | zaber, default apt) and
``LABRIG_STAGE_MODEL`` (default K10CR1 / X-RSW60C).
"""

from __future__ import annotations

import os

import pytest

from drivers.stage import open_stage
from rigcore.config import StageConfig


@pytest.fixture
def real_stage(request):
    port = request.config.getoption("--stage-port")
    if not port:
        pytest.skip("no --stage-port given: real-hardware test skipped")
    protocol = os.environ.get("LABRIG_STAGE_PROTOCOL", "apt")
    model = os.environ.get("LABRIG_STAGE_MODEL", "K10CR1" if protocol == "apt" else "X-RSW60C")
    opened = open_stage(StageConfig(driver=protocol, port=port, model=model))
    stage, close = opened.device, opened.close
    yield stage
    close()


def test_real_stage_answers(real_stage) -> None:
    ident = real_stage.identify()
    assert ident.serial_number and ident.firmware
    st = real_stage.status()
    r = real_stage.position()
    assert r.sent_time_s <= r.host_time_s
    assert abs(r.position_deg - st.position_deg) < 360.0
