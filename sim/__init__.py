"""The rfidnav simulator: a seeded world that produces exactly the messages real hardware would."""
