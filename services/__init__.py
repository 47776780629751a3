"""rfidnav services: each a pure core (``core.py``) and a thin zenoh shell (``main.py``)."""
