"""Training-side tools of DELS-MVS: synthetic data (synth), training and evaluation programs."""
