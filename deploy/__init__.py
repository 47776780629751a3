"""Deployment files shipped with rfidnav: host profiles, site files, zenoh configs, systemd units.

Found at run time through ``importlib.resources`` (``rfidnav.deploy``), so an installed wheel and
a checkout read the same files.
"""
