"""Make the secrets of a secure fleet: a CA, the router's TLS certificate, one password per role
and one identity per cell, and the filled-in router and client configurations.

    python broker_cfg/make_fleet_secrets.py --out fleet-secrets --host 10.0.0.5 [--host hub.lan] \
        --cells 4 [--cell arm-7 ...] [--fleet NAME]
    python broker_cfg/make_fleet_secrets.py --out fleet-secrets --host 10.0.0.5 --cell cell-4
        # later: add a cell (the others and every password stay as they are)
    python broker_cfg/make_fleet_secrets.py --out fleet-secrets --host 10.0.0.5 --rotate cell-2
        # a new password for one cell (or role) only

writes into ``--out``:

    ca.pem, ca.key          the fleet CA (keep ca.key off the fleet machines)
    router.pem, router.key  the router's certificate (subjectAltName: every --host) and key
    users.txt               ``user:password``: one line per role and one per cell (actor-CELL),
                            the router's dictionary
    router.json5            broker_cfg/lan-secure-router.json5 with its paths set to --config-dir
                            (and, with --fleet, its access control bound to that one fleet)
    client-ROLE.json5       broker_cfg/lan-secure-client.json5 filled in for each role
    client-actor-CELL.json5 each cell's own identity (user actor-CELL), which the router lets
                            use only CELL's keys: its reset plans and results, status,
                            telemetry, robot channels, heartbeat, lease and ingest queries
                            ``store/ingest/CELL/...`` (the store binds the episode to the key's
                            cell). There is no shared actor credential: ``--cells N`` (cell-0 ..
                            cell-N-1) and ``--cell CELL`` name the cells; cells made by an earlier
                            run are kept (``--remove-cell`` drops one)
    checkpoint-signing.key  the learner's Ed25519 key for checkpoint announcements, and .pub:
    checkpoint-signing.pub  a secure fleet requires signed checkpoints (bus/signing.py)
    compose.cells.yaml      one actor service per cell for deploy/compose.yaml, each mounting
                            only roles/actor-CELL/
    roles/ROLE/             what one role's machine or container mounts, and nothing else:
                            client-ROLE.json5 + ca.pem (roles/router/: router.json5,
                            router.pem, router.key, users.txt, ca.pem); the learner's bundle
                            holds checkpoint-signing.key; the actor's, the operator's (for
                            `autoil run --fleet-secrets`) and the store's (it keeps only
                            signed uploads) the .pub. No bundle holds ca.key.

Every file but the certificates is mode 0600 from the moment it is created (folders 0700). Files
are read at run time from ``--config-dir`` (default: the absolute ``--out`` folder; use
``/etc/autoil/zenoh`` when you copy a bundle there).
Running it again keeps the CA, the existing cells and passwords (new roles and cells get new ones,
``--rotate NAME`` gives one user a new one) and re-issues the router certificate, so adding a host
name or a cell is one command; the router reads users and rules at start, so restart it then
(clients reconnect by themselves). Needs the ``openssl`` command.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import secrets
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROLES = ("store", "success", "reset", "learner", "operator", "viewer")
"""The service roles (one user each); cells are users ``actor-CELL`` (``--cell``/``--cells``)."""
TEMPLATE_DIR = "/etc/autoil/zenoh"
DAYS = 825
FLEET_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")  # bus/keys.py's check_id


def _openssl(*args: str) -> None:
    # umask 077 in the child: the keys it writes are 0600 from their first byte (a chmod after
    # would leave a window in which another user can open them); certificates are opened up after
    res = subprocess.run(
        ["openssl", *args], capture_output=True, text=True, preexec_fn=lambda: os.umask(0o077)
    )
    if res.returncode != 0:
        raise RuntimeError(f"openssl {' '.join(args[:2])} failed: {res.stderr.strip()[-500:]}")


def _private(path: Path, text: str) -> None:
    """Write ``text`` to ``path``, readable by its owner only from the moment it exists."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)  # a file that was already there keeps no wider mode either
    with os.fdopen(fd, "w") as f:
        f.write(text)


def make_ca(out: Path, name: str) -> None:
    """A self-signed EC CA in ``out/ca.pem`` + ``out/ca.key``, unless one is there already."""
    if (out / "ca.pem").exists() and (out / "ca.key").exists():
        return
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        str(out / "ca.key"),
        "-out",
        str(out / "ca.pem"),
        "-days",
        str(DAYS),
        "-subj",
        f"/CN={name}",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
    )
    (out / "ca.pem").chmod(0o644)


def make_router_cert(out: Path, hosts: list[str]) -> None:
    """``out/router.pem`` + ``router.key`` signed by the CA, naming every host (DNS or IP)."""
    sans = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            sans.append(f"IP:{h}")
        except ValueError:
            sans.append(f"DNS:{h}")
    ext = out / "router.ext"
    ext.write_text(
        f"subjectAltName={','.join(sans)}\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n"
    )
    csr = out / "router.csr"
    _openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
        "-keyout",
        str(out / "router.key"),
        "-out",
        str(csr),
        "-subj",
        f"/CN={hosts[0]}",
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        str(csr),
        "-CA",
        str(out / "ca.pem"),
        "-CAkey",
        str(out / "ca.key"),
        "-CAcreateserial",
        "-out",
        str(out / "router.pem"),
        "-days",
        str(DAYS),
        "-extfile",
        str(ext),
    )
    (out / "router.pem").chmod(0o644)
    csr.unlink()
    ext.unlink()


def read_users(out: Path) -> dict[str, str]:
    """The user -> password table of ``out/users.txt`` (empty when there is none)."""
    table: dict[str, str] = {}
    users = out / "users.txt"
    if users.exists():
        for line in users.read_text().splitlines():
            if ":" in line:
                user, pw = line.split(":", 1)
                table[user] = pw
    return table


def passwords(out: Path, users: tuple[str, ...], rotate: Sequence[str] = ()) -> dict[str, str]:
    """The user -> password table in ``out/users.txt`` for exactly ``users``: existing passwords
    kept (but those in ``rotate``), new users get new ones, users not listed are removed."""
    old = read_users(out)
    table = {
        u: old[u] if u in old and u not in rotate else secrets.token_urlsafe(24) for u in users
    }
    _private(out / "users.txt", "".join(f"{u}:{p}\n" for u, p in table.items()))
    return table


def bind_fleet(router: str, fleet: str | None) -> str:
    """The router config with every ACL rule on ``autoil/*/...`` narrowed to ``autoil/FLEET/...``
    (the template's rules allow each role's keys in any fleet)."""
    if fleet is None:
        return router
    if not FLEET_RE.fullmatch(fleet) or ".." in fleet:
        raise ValueError(f"--fleet {fleet!r}: letters, digits, '.', '_' and '-' only")
    return router.replace('"autoil/*/', f'"autoil/{fleet}/')


CELL_SCOPED = {  # a key expression of the template's actor rules -> its per-cell form
    '"autoil/*/reset/*/': '"autoil/*/reset/{cell}/',
    '"autoil/*/telemetry/*/': '"autoil/*/telemetry/{cell}/',
    '"autoil/*/robot/*/': '"autoil/*/robot/{cell}/',
    '"autoil/*/heartbeat/actor/*"': '"autoil/*/heartbeat/actor/{cell}"',
    '"autoil/*/alive/actor/*"': '"autoil/*/alive/actor/{cell}"',
    '"autoil/*/heartbeat/robot-driver/*"': '"autoil/*/heartbeat/robot-driver/{cell}"',
    '"autoil/*/alive/robot-driver/*"': '"autoil/*/alive/robot-driver/{cell}"',
    '"autoil/*/store/ingest/*/*/*"': '"autoil/*/store/ingest/{cell}/*/*"',
    '"autoil/*/recipe/lease/*"': '"autoil/*/recipe/lease/{cell}"',
}
SHARED_BY_CELLS = (
    '"autoil/*/checkpoints/*"',
    '"autoil/*/store/checkpoints/get"',
    '"autoil/*/store/checkpoints/list"',
    '"autoil/*/heartbeat/import/*"',
    '"autoil/*/alive/import/*"',
)
"""The actor rules' key expressions that stay fleet-wide for a cell: the checkpoints of the
policies it follows, and the heartbeat of an import it runs."""
RULE_RE = re.compile(r"^      \{\n(?:^(?!      \}).*\n)*?^      \},\n", re.M)


def check_cells(cells: Sequence[str]) -> None:
    """Cell ids for per-cell identities: ids, and none a prefix of another's episode ids
    (``cell-1`` sends ids ``cell-1-...``, so a cell ``cell-1-x`` could not be told apart)."""
    for cell in cells:
        if not FLEET_RE.fullmatch(cell) or ".." in cell:
            raise ValueError(f"--cell {cell!r}: letters, digits, '.', '_' and '-' only")
    for a in cells:
        for b in cells:
            if a != b and b.startswith(a + "-"):
                raise ValueError(
                    f'--cell {a} and --cell {b}: {a}\'s episode ids ("{a}-...") '
                    f"would include {b}'s; rename one"
                )


def cell_identities(router: str, cells: Sequence[str]) -> str:
    """The router config with, per cell, a user ``actor-CELL`` whose rules are the actor
    role's with every cell-scoped key expression narrowed to that cell: its own reset plans and
    results, status, telemetry, robot channels, heartbeat, and episode ids ``CELL-...``."""
    if not cells:
        return router
    check_cells(cells)
    blocks = [b for b in RULE_RE.findall(router) if re.search(r'^        id: "actor-', b, re.M)]
    if len(blocks) != 6:
        raise ValueError(f"the router template has {len(blocks)} actor rules, expected 6")
    rules, subjects, policies = [], [], []
    for cell in cells:
        ids = []
        for block in blocks:
            name = re.search(r'id: "(actor-[a-z-]+)"', block).group(1)  # type: ignore[union-attr]
            text = block.replace(f'id: "{name}"', f'id: "{name}@{cell}"')
            for wide, narrow in CELL_SCOPED.items():
                text = text.replace(wide, narrow.format(cell=cell))
            left = [
                e
                for e in re.findall(r'"autoil/[^"]*"', text)  # each names the cell
                if f"/{cell}" not in e and e not in SHARED_BY_CELLS
            ]  # or is shared
            if left:
                raise ValueError(
                    f"the actor rule {name} has key expressions no per-cell form covers: {left}"
                )
            rules.append(text)
            ids.append(f"{name}@{cell}")
        subjects.append(f'      {{ id: "actor-{cell}", usernames: ["actor-{cell}"] }},\n')
        policies.append(
            f'      {{\n        id: "actor-{cell}",\n        subjects: ["actor-{cell}"],'
            f"\n        rules: {json.dumps(ids)},\n      }},\n"
        )
    anchors = ("    ],\n    subjects: [\n", "    ],\n    policies: [\n", "    ],\n  },\n}")
    if not all(router.count(a) == 1 for a in anchors):
        raise ValueError("the router template's access_control layout changed: cannot add cells")
    everyone = '        subjects: ["store", "success", "reset", "learners", "operators", "viewers"'
    if router.count(everyone) != 1:
        raise ValueError("the router template's 'everyone' policy changed: cannot add cells")
    router = router.replace(everyone, everyone + "".join(f', "actor-{c}"' for c in cells))
    for anchor, extra in zip(anchors, (rules, subjects, policies)):
        router = router.replace(anchor, "".join(extra) + anchor)
    return router


def write_configs(
    out: Path,
    config_dir: str,
    connect_host: str,
    port: int,
    table: dict[str, str],
    fleet: str | None = None,
    cells: Sequence[str] = (),
) -> None:
    """router.json5 and client-ROLE.json5 (and client-actor-CELL.json5) from the templates next
    to this script."""
    router = (HERE / "lan-secure-router.json5").read_text()
    router = router.replace(TEMPLATE_DIR, config_dir).replace(
        "tls/0.0.0.0:7447", f"tls/0.0.0.0:{port}"
    )
    router = bind_fleet(cell_identities(router, cells), fleet)
    _private(out / "router.json5", router)
    client = (HERE / "lan-secure-client.json5").read_text().replace(TEMPLATE_DIR, config_dir)
    client = client.replace('"tls/ROUTER_HOST:7447"', f'"tls/{connect_host}:{port}"')
    for role, pw in table.items():
        text = client.replace('user: "ROLE"', f'user: "{role}"')
        _private(
            out / f"client-{role}.json5", text.replace('password: "PASSWORD"', f'password: "{pw}"')
        )


ROUTER_FILES = ("router.json5", "router.pem", "router.key", "users.txt", "ca.pem")


SIGNING_KEY, SIGNING_PUB = "checkpoint-signing.key", "checkpoint-signing.pub"


def bundle_files(role: str) -> tuple[str, ...]:
    """The files of ``roles/ROLE/``: what that role reads at run time."""
    if role == "router":
        return ROUTER_FILES
    extra = {
        "learner": (SIGNING_KEY,),
        "actor": (SIGNING_PUB,),
        "operator": (SIGNING_PUB,),
        "store": (SIGNING_PUB,),
    }
    kind = "actor" if role.startswith("actor-") else role  # actor-CELL: one cell's identity
    return (f"client-{role}.json5", "ca.pem", *extra.get(kind, ()))


def make_signing_key(out: Path) -> None:
    """``out/checkpoint-signing.{key,pub}`` once (kept on later runs: actors hold the .pub)."""
    if not (out / SIGNING_KEY).exists():
        sys.path.insert(0, str(HERE.parent))
        from bus.signing import generate_keypair

        generate_keypair(out)


def write_bundles(out: Path, roles: list[str]) -> None:
    """``out/roles/ROLE/`` for the router and every role: copies of its own files only, so a
    container or host that mounts its bundle holds no other role's password and never the CA
    key. Files left from an earlier run that no longer belong are removed."""
    for role in ["router", *roles]:
        folder = out / "roles" / role
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        keep = set(bundle_files(role))
        for stale in folder.iterdir():
            if stale.name not in keep:
                stale.unlink()
        for name in keep:
            text = (out / name).read_text()
            if name.endswith((".pem", ".pub")):
                (folder / name).write_text(text)
                (folder / name).chmod(0o644)
            else:
                _private(folder / name, text)


COMPOSE_CELLS = "compose.cells.yaml"
ACTOR_IMAGE = "autoil:0.1.0"


def write_compose_cells(out: Path, cells: Sequence[str]) -> None:
    """``out/compose.cells.yaml``: one actor service per cell for deploy/compose.yaml, each
    mounting only its own cell's bundle (``roles/actor-CELL``, by absolute path) and keeping its
    spool in a volume of its own:
    ``docker compose -f deploy/compose.yaml -f OUT/compose.cells.yaml up -d``."""
    roles = (out / "roles").resolve()
    lines = [
        "# Made by broker_cfg/make_fleet_secrets.py (do not edit: it is rewritten on every run).",
        "# One simulated Lift cell per service, each with its own identity and nothing else:",
        f"#   docker compose -f deploy/compose.yaml -f {out / COMPOSE_CELLS} up -d",
        "services:",
    ]
    for cell in cells:
        zenoh = f"{TEMPLATE_DIR}/client-actor-{cell}.json5"
        argv = ["actor", "--cell", cell, "--env", "Lift", "--policy", "scripted"]
        argv += ["--follow-resets", "--spool", "/var/lib/autoil/spool", "--config", zenoh]
        argv += ["--set", f'actor.checkpoint_public_key="{TEMPLATE_DIR}/{SIGNING_PUB}"']
        lines += [
            f"  actor-{cell}:",
            f"    image: {ACTOR_IMAGE}",
            "    restart: unless-stopped",
            "    depends_on: [router]",
            f"    command: {json.dumps(argv)}",
            "    volumes:",
            f"      - {json.dumps(f'{roles}/actor-{cell}:{TEMPLATE_DIR}:ro')}",
            f"      - spool-{cell}:/var/lib/autoil/spool",
            "    stop_grace_period: 90s",
        ]
    lines += ["volumes:", *(f"  spool-{cell}:" for cell in cells)]
    (out / COMPOSE_CELLS).write_text("\n".join(lines) + "\n")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="make_fleet_secrets.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument(
        "--host",
        action="append",
        required=True,
        help="a name or IP clients use to reach the router (repeatable; the first "
        "one goes into the client configs unless --connect-host)",
    )
    p.add_argument("--connect-host", help="router host written into the client configs")
    p.add_argument("--port", type=int, default=7447, help="router TLS port")
    p.add_argument(
        "--config-dir",
        help="where the files will be read at run time (default: the absolute --out folder)",
    )
    p.add_argument("--role", action="append", help=f"service roles (default: {', '.join(ROLES)})")
    p.add_argument("--ca-name", default="autoil fleet CA", help="CA common name")
    p.add_argument(
        "--fleet",
        help="bind the router's access control to one fleet name (bus.fleet; default: any fleet)",
    )
    p.add_argument(
        "--cells",
        type=int,
        metavar="N",
        help="cells cell-0 .. cell-N-1, each with its own identity (added to --cell's)",
    )
    p.add_argument(
        "--cell",
        action="append",
        default=[],
        help="a cell with its own identity (repeatable): user actor-CELL, "
        "client-actor-CELL.json5, roles/actor-CELL/, allowed only its own cell's keys; "
        "cells of an earlier run in --out are kept",
    )
    p.add_argument(
        "--remove-cell",
        action="append",
        default=[],
        metavar="CELL",
        help="drop a cell's identity (its bundle is deleted; restart the router)",
    )
    p.add_argument(
        "--rotate",
        action="append",
        default=[],
        metavar="NAME",
        help="a new password for this cell or role only (repeatable; restart the router and "
        "hand the new bundle to that cell or service alone)",
    )
    return p


def plan_cells(out: Path, args: argparse.Namespace) -> list[str]:
    """The fleet's cells: those of an earlier run in ``out`` (users ``actor-CELL``), then
    ``--cell`` and ``--cells``, less ``--remove-cell``. ValueError when none is left, or for the
    shared ``actor`` role."""
    if args.role and "actor" in args.role:
        raise ValueError(
            "--role actor: there is no shared actor credential (one cell could act for every "
            "other); give each cell its own identity with --cell CELL or --cells N"
        )
    if args.cells is not None and not 0 <= args.cells <= 10_000:
        raise ValueError(f"--cells {args.cells}: 0 .. 10000")
    cells = [u[len("actor-") :] for u in read_users(out) if u.startswith("actor-")]
    for cell in [*args.cell, *(f"cell-{i}" for i in range(args.cells or 0))]:
        if cell not in cells:
            cells.append(cell)
    unknown = [c for c in args.remove_cell if c not in cells]
    if unknown:
        raise ValueError(f"--remove-cell {', '.join(unknown)}: no such cell (cells: {cells})")
    cells = [c for c in cells if c not in args.remove_cell]
    if not cells:
        raise ValueError(
            "no cells: name them with --cells N (cell-0 .. cell-N-1) or --cell CELL; every "
            "actor joins a secure fleet with its own cell's identity"
        )
    check_cells(cells)
    return cells


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out: Path = args.out
    try:
        bind_fleet("", args.fleet)
        cells = plan_cells(out, args)
        roles = tuple(args.role or ROLES)
        users = roles + tuple(f"actor-{c}" for c in cells)
        stale = [n for n in args.rotate if n not in users and f"actor-{n}" not in users]
        if stale:
            raise ValueError(f"--rotate {', '.join(stale)}: no such cell or role")
    except ValueError as exc:
        print(f"make_fleet_secrets: {exc}", file=sys.stderr)
        return 2
    out.mkdir(mode=0o700, parents=True, exist_ok=True)
    out.chmod(0o700)  # a folder that was there already: only its owner lists the secrets
    config_dir = args.config_dir or str(out.resolve())
    try:
        make_ca(out, args.ca_name)
        make_router_cert(out, args.host)
        make_signing_key(out)
    except (RuntimeError, FileNotFoundError) as exc:
        print(f"make_fleet_secrets: {exc}", file=sys.stderr)
        return 2
    old = set(read_users(out))
    rotate = [n if n in users else f"actor-{n}" for n in args.rotate]
    table = passwords(out, users, rotate)
    try:
        write_configs(
            out,
            config_dir,
            args.connect_host or args.host[0],
            args.port,
            table,
            args.fleet,
            cells,
        )
    except ValueError as exc:
        print(f"make_fleet_secrets: {exc}", file=sys.stderr)
        return 2
    gone = sorted(old - set(table))
    for user in gone:  # a removed cell (or the shared actor of an older run): no file left
        (out / f"client-{user}.json5").unlink(missing_ok=True)
        folder = out / "roles" / user
        if folder.is_dir():
            for f in folder.iterdir():
                f.unlink()
            folder.rmdir()
    write_bundles(out, list(table))
    write_compose_cells(out, cells)
    names = sorted(os.listdir(out))
    print(f"wrote {out}: {', '.join(names)} (files read from {config_dir} at run time)")
    print(f"cells ({len(cells)}), each its own identity in roles/actor-CELL/: {', '.join(cells)}")
    changed = sorted((set(table) - old) | set(rotate) | set(gone))
    if old and changed:
        print(
            f"changed: {', '.join(changed)}; restart the router (roles/router/) so it reads them, "
            "and hand the new bundles to their cells or services only"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
