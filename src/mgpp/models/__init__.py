"""Model components: the frozen language encoder and the learned networks."""
