"""Collision avoidance: sphere models fitted to a robot's collision geometry, the pairs that may
collide, obstacles (:class:`World`) and batched signed distances with exact gradients."""
