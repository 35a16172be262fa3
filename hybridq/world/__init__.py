"""The batched world: env configs to scenarios, generated worlds, outcome codes, the world's
features and the tick of its step (torch and fused backends). Imports maps and planning."""
