"""Device stream rows declared once: sessions declares its stream tables from the same tuples."""

from __future__ import annotations

import pytest

from rigcore import streams
from sessions import schema


def test_sessions_stream_tables_are_the_device_streams():
    assert schema.STREAM_COLUMNS["stage"] is streams.STAGE_STREAM
    assert schema.STREAM_COLUMNS["mocap"] is streams.MOCAP_STREAM
    assert schema.Column is streams.Column


def test_column_names_follow_the_declaration():
    assert streams.MOCAP_COLUMNS == (
        "host_time_s", "server_time_s", "frame_number", "body", "x_m", "y_m", "z_m",
        "qx", "qy", "qz", "qw", "mean_error_m", "tracked",
    )
    assert streams.STAGE_COLUMNS == ("host_time_s", "position_deg", "velocity_deg_s", "moving",
                                     "homed")
    assert [c.name for c in streams.pose_columns("target", "T")] == \
        streams.pose_column_names("target")


def test_a_bad_column_is_refused():
    with pytest.raises(ValueError, match="kind"):
        streams.Column("x_m", "double")
    with pytest.raises(ValueError, match="letters"):
        streams.Column("1x")
