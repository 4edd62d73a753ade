"""Cycle-of-Learning (Goecks et al., AAMAS 2020): continuous control from demonstrations and interventions."""
