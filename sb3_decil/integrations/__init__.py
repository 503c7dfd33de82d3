"""Bridges to other libraries; each imports its library only when imported itself.

- :mod:`sb3_decil.integrations.imitation`: ``ImitationTrainer``, a drop-in for imitation's
  ``bc.BC`` around any sb3_decil policy (DAgger included), and ``RecordExecutedActions``.
- :mod:`sb3_decil.integrations.minari`: ``minari_episodes``, what ``Demos.from_minari`` reads.
"""
