"""Learning: datasets over recorded episodes, the diffusion policy, training, the policy
adapter the control process runs, and the training worker of the server's queue."""
