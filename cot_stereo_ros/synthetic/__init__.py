"""Synthetic stereo scenes with exact ground truth: the scene generator (``scenes``: streets and
Scene Flow-like objects, drives), the planar z-buffer renderer and camera model (``render``) and
the texture bank (``textures``). ``python -m cot_stereo_ros.synthetic.scenes OUT`` writes a folder."""
