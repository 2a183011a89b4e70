"""The DiT action expert: configuration, token packing, CaPE, the network."""

from tether_expert.model.config import EXPERT_PRESETS, ExpertConfig, expert_preset
from tether_expert.model.dit import ActionExpert, ExpertContext, Prepared, count_parameters

__all__ = ["EXPERT_PRESETS", "ActionExpert", "ExpertConfig", "ExpertContext", "Prepared",
           "count_parameters", "expert_preset"]
