"""Suite-wide settings."""

from hypothesis import settings

# The same examples on every run and machine: a property test that fails, fails again on the
# next run, and CI never meets an example that the developers' runs did not (hypothesis draws
# them at random otherwise).
settings.register_profile("rehabgp", derandomize=True, deadline=None)
settings.load_profile("rehabgp")
