"""MetaGrasp models: the affordance interpreter network, the MAG baseline, training and inference (needs torch)."""
