"""rfidnav: UHF RFID vehicle localization services over Eclipse Zenoh."""

__version__ = "0.1.0"
