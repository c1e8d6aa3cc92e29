"""Viewers: a rerun recording of episodes (RGB-D, the policy's cloud, chunks, predictions).

``pointact.viz.rerun_viewer``: ``ViewerConfig``, ``policy_inputs``, ``log_episode``, ``record``. rerun
(``pip install 'pointact[viewer]'``) loads only when a recording is made.
"""
