"""What a trained actor is: the paper's actor networks and the policy file that carries them.

No ROS and no environment here. torch is imported only by `policies.networks` (training);
loading a policy file and running it (`policies.policy_file`, `policies.numpy_actor`) need
numpy and safetensors alone.
"""

from .arch import ACTOR_KINDS, ALGOS, ActorSpec, n_features, parameter_counts, total_parameters
from .policy_file import Policy, PolicyCard, PolicyFileError, load_policy, save_policy
from .shipped import default_policy, shipped_policies

__all__ = [
    "ACTOR_KINDS", "ALGOS", "ActorSpec", "n_features", "parameter_counts", "total_parameters",
    "Policy", "PolicyCard", "PolicyFileError", "load_policy", "save_policy",
    "default_policy", "shipped_policies",
]
