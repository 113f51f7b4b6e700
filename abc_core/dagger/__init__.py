"""DAgger: the intervention state machine, the passive-leader mapping, and the rounds built on them."""
