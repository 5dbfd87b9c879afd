"""``--validate K``: fly K of a campaign's cases over MAVLink and compare with the in-process ones.

Each chosen case is flown by this app's Flight (the supervisor, the real MAVLink conversation,
take-off to landing) against a MockAutopilot with the case's plant, autopilot gains, world and
estimate, on loopback UDP; the link's round trip becomes the mock's latency (half each way).
"""

from __future__ import annotations

import asyncio
import math
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from campaign.cases import case_config
from campaign.config import CampaignConfig, stream
from campaign.engine import case_seed
from mavio import open_endpoint
from mavio.impair import ImpairmentParams
from mock_autopilot.runner import MockAutopilot, MockConfig
from offboard.app import Flight, FlightConfig
from offboard.flightlog import FlightLog

#: the mock lockstepped at full speed: its clock waits for each setpoint, so a validation flight
#: is the same at any load of the machine (docs/mock_autopilot.md, "Lockstep")
VALIDATION_SPEED = math.inf


async def _fly_mavlink(cfg: CampaignConfig, i: int, controller: str, log_dir: Path
                       ) -> dict[str, Any]:
    case = case_config(cfg.case_params(i), controller, cfg.trajectory, cfg.duration_s,
                       case_seed(cfg, i), control_rate_hz=cfg.control_rate_hz)
    one_way = ImpairmentParams(latency_s=case.delay_s / 2.0)
    scenario = replace(case.scenario, link_up=one_way, link_down=one_way)
    ep = await open_endpoint("udpin:127.0.0.1:0", source_system=1, source_component=191)
    assert ep.local_address is not None
    mock = MockAutopilot(MockConfig(
        link=f"udpout:127.0.0.1:{ep.local_address[1]}", lock_peer=True, speed=VALIDATION_SPEED,
        lockstep=True,
        scenario=scenario, seed=case.seed, mass_scale=case.mass_scale,
        vehicle=case.plant_vehicle, aero=case.plant_aero,
        autopilot_params=case.autopilot_params))
    await mock.start()
    try:
        flight = Flight(ep, FlightConfig(
            trajectory=case.trajectory, vehicle=case.vehicle, duration_s=case.duration_s,
            setpoint="position" if controller == "position" else "attitude",
            integral=controller == "lqi", hover_thrust=case.hover_thrust,
            telemetry_rate_hz=cfg.control_rate_hz, dedicated_link=True), FlightLog(log_dir))
        result = await flight.run()
    finally:
        await mock.stop()
        ep.close()
    return result.summary


def validate(cfg: CampaignConfig, cases: list[dict[str, Any]], k: int,
             seed: int = 0) -> dict[str, Any]:
    """Fly k seeded-random cases (each with every controller) over MAVLink; the agreement.
    ``cases``: the campaign's results (a case some controller did not fly is not chosen)."""
    by_key = {(r["case"], r["controller"]): r for r in cases}
    ids = sorted({r["case"] for r in cases
                  if all((r["case"], c) in by_key for c in cfg.controllers)})
    pick = sorted(stream(cfg.seed, "validation", seed).choice(
        ids, size=min(k, len(ids)), replace=False).tolist())
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in pick:
            for c in cfg.controllers:
                s = asyncio.run(_fly_mavlink(cfg, i, c, Path(tmp) / f"{i}-{c}"))
                rows.append({"case": i, "controller": c, "ok_mavlink": s["ok"],
                             "rmse_mavlink_m": s["rmse_m"],
                             "rmse_inprocess_m": by_key[(i, c)].get("rmse_est_m"),
                             "reason_mavlink": s["reason"]})
    ratios = [r["rmse_inprocess_m"] / r["rmse_mavlink_m"] for r in rows
              if r["rmse_mavlink_m"] and r["rmse_inprocess_m"]]
    worst = max(ratios, key=lambda q: abs(np.log(q))) if ratios else None
    return {"cases": rows, "ratio_p50": float(np.median(ratios)) if ratios else None,
            "ratio_worst": worst}
