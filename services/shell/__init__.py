"""The zenoh side of every service: bus helper, the one service shell, argument handling."""
