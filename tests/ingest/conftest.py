from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from ingest.schema import (
    FEATURES,
    JOINT_STATES,
    PART_EVENTS,
    PROGRAMS,
    TCP_POSES,
    TRANSFORMS,
    Role,
)

T0 = 1_765_000_000_000_000_000


def small_tables(n_tcp: int = 500, seed: int = 3) -> dict[Role, pa.Table]:
    """A tiny hand-built log: one part, two features, a program, TCP poses, joints."""
    rng = np.random.default_rng(seed)
    ev = pa.Table.from_pylist(
        [
            dict(
                log_time_ns=T0 + k * 10**9,
                stamp_ns=T0 + k * 10**9 - 7,
                part_id="SN-1",
                job_id="J-1",
                program_id="PRG",
                fixture_id="FX-01",
                event=e,
                topic="/cell/part_events",
            )
            for k, e in ((0, "start"), (3, "end"))
        ],
        schema=PART_EVENTS,
    )
    t = T0 + 1000 + np.arange(n_tcp, dtype=np.int64) * 4_000_000
    q = rng.normal(size=(n_tcp, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    tcp = pa.Table.from_pydict(
        dict(
            log_time_ns=t,
            stamp_ns=t - 3,
            frame_id=["base"] * n_tcp,
            x_mm=rng.uniform(-900, 900, n_tcp),
            y_mm=rng.uniform(-900, 900, n_tcp),
            z_mm=rng.uniform(0, 900, n_tcp),
            qw=q[:, 0],
            qx=q[:, 1],
            qy=q[:, 2],
            qz=q[:, 3],
            topic=["/robot/tcp_pose"] * n_tcp,
        ),
        schema=TCP_POSES,
    )
    tf = pa.Table.from_pylist(
        [
            dict(
                log_time_ns=T0 - 100,
                stamp_ns=T0 - 100,
                parent_frame="base",
                child_frame=child,
                x_mm=800.0 + i,
                y_mm=-250.0,
                z_mm=150.5,
                qw=1.0,
                qx=0.0,
                qy=0.0,
                qz=0.0,
                topic="/tf_static",
            )
            for i, child in enumerate(("FX-01", "FX-02"))
        ],
        schema=TRANSFORMS,
    )
    prog = pa.Table.from_pylist(
        [
            dict(
                log_time_ns=T0 - 50,
                stamp_ns=T0 - 51,
                program_id="PRG",
                index=i,
                x_mm=10.0 * i,
                y_mm=5.0,
                z_mm=20.0,
                qw=0.0,
                qx=1.0,
                qy=0.0,
                qz=0.0,
                motion="ptp" if i == 0 else "lin",
                speed_mm_s=25.0,
                laser_power_w=1800.0,
                topic="/cell/programs",
            )
            for i in range(4)
        ],
        schema=PROGRAMS,
    )
    feat = pa.Table.from_pylist(
        [
            dict(
                log_time_ns=T0 + 100 + i,
                stamp_ns=T0 + 99 + i,
                part_id="SN-1",
                feature_id=f"F{i + 1}",
                nominal_x_mm=10.0 + 100 * i,
                nominal_y_mm=20.0 + 50 * i,
                nominal_z_mm=0.0,
                measured_x_mm=10.3 + 100 * i,
                measured_y_mm=19.8 + 50 * i,
                measured_z_mm=0.1,
                sigma_mm=0.005,
                sensor_id="probe-1",
                topic="/cell/probe/features",
            )
            for i in range(2)
        ],
        schema=FEATURES,
    )
    js = pa.Table.from_pylist(
        [
            dict(
                log_time_ns=T0 + 2000 + k * 10_000_000,
                stamp_ns=T0 + 1999 + k * 10_000_000,
                joint=f"joint_{j + 1}",
                position=0.1 * j + 0.01 * k,
                velocity=0.02,
                effort=1.5 * j,
                topic="/robot/joint_states",
            )
            for k in range(5)
            for j in range(6)
        ],
        schema=JOINT_STATES,
    )
    return {
        Role.PART_EVENT: ev,
        Role.TCP_POSE: tcp,
        Role.TRANSFORM: tf,
        Role.PROGRAM: prog,
        Role.FEATURE: feat,
        Role.JOINT_STATE: js,
    }


@pytest.fixture
def tables() -> dict[Role, pa.Table]:
    return small_tables()


def assert_tables_close(got: pa.Table, want: pa.Table, atol: float = 1e-9) -> None:
    assert got.schema.equals(want.schema), (got.schema, want.schema)
    assert got.num_rows == want.num_rows
    for name in want.column_names:
        a, b = got.column(name), want.column(name)
        if pa.types.is_floating(b.type):
            np.testing.assert_allclose(a.to_numpy(), b.to_numpy(), rtol=0, atol=atol, err_msg=name)
        else:
            assert a.to_pylist() == b.to_pylist(), name
