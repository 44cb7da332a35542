"""Frozen-dataclass configs with presets, and the values their fields allow."""

# every config module, so that the rules and kinds each registers are known to configs.base
# whichever module is imported first
from bmocap_jax.configs import evaluator as _evaluator  # noqa: F401
from bmocap_jax.configs import generator as _generator  # noqa: F401
from bmocap_jax.configs import synthesis as _synthesis  # noqa: F401
from bmocap_jax.configs import tokenizer as _tokenizer  # noqa: F401
from bmocap_jax.configs import trajectory as _trajectory  # noqa: F401
