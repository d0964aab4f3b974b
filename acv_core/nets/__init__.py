"""The networks: shared layers, cost volumes and heads, ACVNet, ACVNet-Fast, the
full-resolution refinement and the builder."""
