"""Offline replay of Krang logs (MCAP, candump): re-estimation, reports, bus playback."""
