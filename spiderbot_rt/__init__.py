"""spiderbot_rt: the onboard runtime of the Spiderbot hexapod."""

__version__ = "0.1.0"
