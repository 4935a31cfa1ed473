"""Shared fixtures for the deploy tests: free loopback ports and a profile that uses them."""

from __future__ import annotations

import socket

import pytest

from polyhop.deploy.bus import BusProfile, load_profile


def free_ports(n: int, kind: int = socket.SOCK_STREAM) -> list[int]:
    """``n`` distinct ports that were free on 127.0.0.1 a moment ago."""
    socks, ports = [], []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def local_profile(processes: list[str]) -> BusProfile:
    ports = free_ports(len(processes))
    return load_profile("local").with_listen(
        {p: [f"tcp/127.0.0.1:{port}"] for p, port in zip(processes, ports)}
    )


@pytest.fixture
def make_profile():
    """``make_profile(["a", "b"])``: the local profile with free ports for those processes."""
    return local_profile
