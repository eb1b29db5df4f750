"""Other stacks, run on this project's task and detector service to compare against it.

Not part of the running system: no role imports them, and they may import any package
(``sb3_ppo`` reuses the actors' mask exchange and the learner's metrics log). Run them
from the checkout: ``python -m baselines.sb3_ppo CONFIG``.
"""
