"""msgbench's own ManiSkill envs (built in code, no downloaded assets) register here."""
