"""tprl-sumo: rule-obeying lane-change agents (Time-Period RL, hybrid A*, MPC, LTL rules) on SUMO."""

__version__ = "0.1.0"
