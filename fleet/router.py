"""`fleet router`: a zenoh router in a Python session, listening where the config says."""

from __future__ import annotations

import logging
import threading

from fleet.config import FleetConfig
from fleet.zenoh_session import open_session

log = logging.getLogger("fleet.router")


def run_router(config: FleetConfig, stop: threading.Event) -> None:
    with open_session(config.zenoh, wait_s=0.0, mode="router") as session:
        log.info("zenoh router %s listening on %s", session.zid(), config.zenoh.router)
        stop.wait()
    log.info("router stopped")
