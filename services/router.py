"""The documented entry point for outside clients: a Zenoh router on ``[services].router_endpoint``.

Services talk to each other directly (each listens on its own locator and connects to the others);
the router connects to all of them as well and listens on the documented endpoint (by default
``tcp/127.0.0.1:7447``), so a user's script, a bridge or ``cdpr monitor --connect`` needs one address
only. It routes; it never touches payloads.
"""

from __future__ import annotations

import sys

from stack import transport

from .common import ServiceContext, service_main

__all__ = ["run", "main", "router_config"]


def router_config(robot):
    """Listens on ``[services].router_endpoint`` and connects to every service; with ``[services.tls]``
    over TLS as the identity ``router`` (which the access rules give no command rights)."""
    from .certs import secure_plan
    svc = robot.config.get("services") or {}
    eps = list((svc.get("endpoints") or {}).values())
    listen, connect, overrides = secure_plan(robot, "router", [svc.get("router_endpoint", "tcp/127.0.0.1:7447")],
                                             eps)
    return transport.make_config(None, mode="router", listen=listen, connect=connect, multicast=False,
                                 gossip=False, overrides=overrides)


def run(ctx: ServiceContext) -> None:
    ctx.ready()
    ctx.log.info("router listening on %s", ctx.svc_cfg.get("router_endpoint"))
    period = ctx._notifier.watchdog_period or 0.4
    while not ctx.stop.wait(min(0.2, period / 2)):
        ctx.watchdog()


def main(argv=None) -> int:
    return service_main("router", run, argv, session_config=router_config)


if __name__ == "__main__":
    sys.exit(main())
