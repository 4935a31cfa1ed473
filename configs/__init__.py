"""The shipped configuration files, installed as the data package ``polyhop.configs``.

Robots, planner, services, perception, zenoh profiles and the built-in scenarios; no code.
Read them through :mod:`polyhop.resources` (``config_dir()``, ``shipped_config(...)``), never by
a path relative to a module's ``__file__``.
"""
