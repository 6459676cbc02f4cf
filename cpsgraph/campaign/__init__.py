"""Campaign data: the observation log (the interface a real campaign enters through)."""

from cpsgraph.campaign.log import CampaignLog, ControlEntry, read_log, write_log

__all__ = ["CampaignLog", "ControlEntry", "read_log", "write_log"]
