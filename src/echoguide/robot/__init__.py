"""Robot side of ultrasound-guided servoing (thesis chapter 4): registration filter (more to come)."""

from echoguide.robot.registration import RegistrationEstimate, RegistrationFilter, registration_sample

__all__ = ["RegistrationEstimate", "RegistrationFilter", "registration_sample"]
