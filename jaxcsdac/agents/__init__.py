"""CSDAC's learners: networks, PPO pieces, the Lyapunov critic and lambda, the agent."""
