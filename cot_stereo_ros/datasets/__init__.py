"""Stereo datasets on disk: readers of the folder layouts (``readers``: KITTI, Middlebury, ETH3D,
Scene Flow, our synthetic folders, plain left/right folders), folders of rectified pairs with the
pair cache's interface (``folder_pairs``) and the torch datasets the trainer reads (``torch_datasets``)."""
