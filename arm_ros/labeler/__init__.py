"""`arm label`'s web tool: a person labels bags by keyboard in the browser (an adapter like nodes/: it
serves the core, io and pipeline over HTTP with Starlette + uvicorn, and imports no ROS).

episodes: the bags being labelled (frames from the one sampler, labels, model suggestions);
server: the routes, the token guard and the uvicorn runner; static/: the page (no CDN).
"""
__all__ = ["episodes", "server"]
