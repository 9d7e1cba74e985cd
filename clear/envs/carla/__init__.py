"""The CARLA backend's server-independent parts: route files, frames, infractions, the connection.

``route_xml`` loads Leaderboard 1.0 / 2.0 route files; ``transforms`` converts CARLA's left-handed world
frame to the project's ego frame (x forward, y left); ``infractions`` maps CARLA events onto the names
``clear.envs.metrics`` scores; ``connection`` holds one synchronous-mode client with back-off and
``SimulatorLost``. Nothing here imports ``carla`` at module level: the package loads without it.
"""
