"""Environments: gymnasium's Taxi-v4 adapter, continuous navigation, scalable grid taxi."""
