"""ManiSkill tasks: registry, scripted experts, env adapters and the rollout loop."""
