"""The wire contract of rfidnav: message models, the topic table, site files."""
