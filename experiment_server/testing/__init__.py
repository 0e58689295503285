"""Stand-ins for peers of the experiment server, speaking the real wire protocol (tests, demo)."""
