"""Actors own the simulation and acting: the MuJoCo env, the actor process, the mask client."""
