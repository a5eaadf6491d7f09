"""motionlm: MotionLM-style multi-agent motion language models for driving.

The core (`motionlm.scene`, `motionlm.features`, `motionlm.aggregate`, `motionlm.runtime`)
imports only numpy, so an exported model runs without torch or highway-env.
"""

__version__ = "0.1.0"
