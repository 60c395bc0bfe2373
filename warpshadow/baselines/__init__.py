"""Contrast baselines: what users have today (Embree shadow rays; pyrender shadow maps to come)."""
