"""The default TCN model shipped with the package (weights, TcnConfig, model card)."""
