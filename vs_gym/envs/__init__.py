"""The Gymnasium environments of vs-gym, one per file."""

from vs_gym.envs.stereo_positioning import StereoPositioningEnv
from vs_gym.envs.stereo_tracking import StereoTrackingEnv

__all__ = ["StereoPositioningEnv", "StereoTrackingEnv"]
