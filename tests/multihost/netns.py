"""Several "hosts" on one Linux machine: a network namespace per host, each with its own address
on a veth pair plugged into one bridge (a LAN switch). Needs root and ``ip`` (iproute2).

    net = NetnsLan.create(["router", "store", "actor-a"])   # 10.N.M.1, .2, .3 on a /24
    proc = net["store"].popen(["python", "-m", "autoil.cli", "store", ...])
    net["actor-a"].cut()      # unplug its cable at the switch: packets vanish, no error
    net["actor-a"].restore()
    net.destroy()             # removes every namespace, veth and the bridge; idempotent

Namespaces are named ``aimh<pid>x<lan>-<host>`` (the creating process and a random LAN id), links
``aimh<lan>br`` / ``aimh<lan>p<i>``; :func:`sweep_stale` removes what a killed run left behind.
Also a small command line for trying the deploy guide by hand::

    python -m tests.multihost.netns up router store actor-a    # prints NAME IP NAMESPACE
    ip netns exec <NAMESPACE> <command>
    python -m tests.multihost.netns down                       # removes every aimh* namespace
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

PREFIX = "aimh"
_NAME_RE = re.compile(rf"^{PREFIX}(\d+)x([0-9a-f]{{4}})-")


class NetnsUnavailable(RuntimeError):
    """This machine (or user) cannot create network namespaces."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")
    return res


def available() -> str | None:
    """None when namespaces can be made here, else the reason they cannot."""
    if os.geteuid() != 0:
        return "needs root (network namespaces and veth pairs)"
    try:
        res = _ip("netns", "list", check=False)
    except FileNotFoundError:
        return "the ip command (iproute2) is not installed"
    if res.returncode != 0:
        return f"ip netns does not work here: {res.stderr.strip()}"
    return None


@dataclass
class Host:
    """One namespace host: ``ns`` (namespace name), ``ip`` (its address), ``port`` (its
    cable's switch end in the root namespace)."""

    name: str
    ns: str
    ip: str
    port: str

    def cmd(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside this host's namespace."""
        return ["ip", "netns", "exec", self.ns, *argv]

    def run(self, argv: Sequence[str], **kw: object) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd(argv), capture_output=True, text=True, **kw)  # type: ignore[call-overload]

    def popen(
        self,
        argv: Sequence[str],
        log: Path,
        env: dict[str, str] | None = None,
        cwd: Path | None = None,
    ) -> subprocess.Popen:
        """Start ``argv`` in the namespace, stdout and stderr to ``log``. ``ip netns exec``
        execs the command, so the Popen's pid is the command's own."""
        f = log.open("w")
        try:
            return subprocess.Popen(
                self.cmd(argv), stdout=f, stderr=subprocess.STDOUT, env=env, cwd=cwd, text=True
            )
        finally:
            f.close()

    def cut(self) -> None:
        """Unplug the host's cable at the switch: its traffic is silently lost."""
        _ip("link", "set", self.port, "down")

    def restore(self) -> None:
        _ip("link", "set", self.port, "up")


@dataclass
class NetnsLan:
    """A bridge and the namespace hosts plugged into it (see the module docstring)."""

    tag: str
    links: str
    """Prefix of this LAN's link names (at most 15 characters each)."""
    subnet: str
    hosts: dict[str, Host] = field(default_factory=dict)

    @classmethod
    def create(cls, names: Sequence[str], owner_pid: int | None = None) -> NetnsLan:
        """Hosts ``names`` get ``.1``, ``.2``, ... of a random 10.x.y.0/24. ``owner_pid``: the
        process whose death makes them stale (default: this one)."""
        why = available()
        if why:
            raise NetnsUnavailable(why)
        lan_id = f"{random.randrange(16**4):04x}"
        tag = f"{PREFIX}{os.getpid() if owner_pid is None else owner_pid}x{lan_id}"
        subnet = f"10.{random.randrange(100, 250)}.{random.randrange(1, 250)}"
        lan = cls(tag=tag, links=f"{PREFIX}{lan_id}", subnet=subnet)
        try:
            try:
                _ip("link", "add", lan.bridge, "type", "bridge")
            except RuntimeError as exc:
                raise NetnsUnavailable(str(exc)) from exc
            _ip("link", "set", lan.bridge, "up")
            for i, name in enumerate(names):
                lan._add_host(name, i)
        except BaseException:
            lan.destroy()
            raise
        return lan

    def _add_host(self, name: str, i: int) -> None:
        ns, port, inner = f"{self.tag}-{name}", f"{self.links}p{i}", f"{self.links}i{i}"
        host = Host(name=name, ns=ns, ip=f"{self.subnet}.{i + 1}", port=port)
        self.hosts[name] = host
        _ip("netns", "add", ns)
        _ip("link", "add", port, "type", "veth", "peer", "name", inner)
        _ip("link", "set", inner, "netns", ns)
        _ip("-n", ns, "link", "set", inner, "name", "eth0")
        _ip("-n", ns, "addr", "add", f"{host.ip}/24", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("link", "set", port, "master", self.bridge)
        _ip("link", "set", port, "up")

    @property
    def bridge(self) -> str:
        return f"{self.links}br"

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def destroy(self) -> None:
        """Remove every namespace (its end of each veth goes with it) and the bridge."""
        for host in self.hosts.values():
            _ip("netns", "del", host.ns, check=False)
            _ip("link", "del", host.port, check=False)
        _ip("link", "del", self.bridge, check=False)


def _namespaces() -> list[str]:
    res = _ip("netns", "list", check=False)
    return [line.split()[0] for line in res.stdout.splitlines() if line.strip()]


def sweep_stale(everything: bool = False) -> int:
    """Remove the namespaces, veths and bridges of runs whose owner process is gone (all of
    ours when ``everything``). Returns how many namespaces were removed."""
    removed, lans = 0, set()
    for ns in _namespaces():
        m = _NAME_RE.match(ns)
        if not m:
            continue
        pid = int(m.group(1))
        if not everything and (pid == os.getpid() or Path(f"/proc/{pid}").exists()):
            continue
        _ip("netns", "del", ns, check=False)
        lans.add(m.group(2))
        removed += 1
    res = _ip("-o", "link", "show", check=False)
    for line in res.stdout.splitlines():
        name = line.split(":")[1].strip().split("@")[0] if ":" in line else ""
        if name.startswith(PREFIX) and (everything or name[len(PREFIX) :][:4] in lans):
            _ip("link", "del", name, check=False)
    return removed


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("up", "down"):
        print(__doc__)
        return 2
    if argv[0] == "down":
        print(f"removed {sweep_stale(everything=True)} namespaces/links")
        return 0
    # Owned by pid 1: they outlive this command and only ``down`` removes them.
    lan = NetnsLan.create(argv[1:] or ["router", "store", "actor-a", "actor-b"], owner_pid=1)
    for h in lan.hosts.values():
        print(f"{h.name:<10} {h.ip:<15} {h.ns}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
