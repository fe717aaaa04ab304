"""Evaluation: grasp policies, the paper's scenarios, success statistics, tables and plots."""
