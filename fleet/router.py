"""`fleet router`: a zenoh router in a Python session, listening where the config says."""

from __future__ import annotations

import logging
import threading

from fleet.config import FleetConfig
from fleet.zenoh_session import open_router

log = logging.getLogger("fleet.router")


def run_router(config: FleetConfig, stop: threading.Event, site: str | None = None) -> None:
    """Run until `stop`; `site` picks a `[zenoh.sites.NAME]` (one router per host)."""
    table = config.zenoh.at_site(site)
    with open_router(config, site) as session:
        secured = "" if table.security is None else " (secured)"
        log.info("zenoh router %s listening on %s%s", session.zid(), ", ".join(table.listen_endpoints()), secured)
        if table.routers:
            log.info("connecting to routers %s", ", ".join(table.routers))
        stop.wait()
    log.info("router stopped")
