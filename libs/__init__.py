"""Small libraries that more than one service uses (each imports only the core).

* ``virtualscene`` -- the virtual box's scene: renderer, trajectories, build errors
* ``segmentation`` -- colour segmentation of instrument markers
"""
