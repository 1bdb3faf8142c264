"""``geomprompt app``: a local web app to break a frame's depth and watch each route repair it.

Two tabs (built with Gradio, the ``[app]`` extra):

* the frame explorer: a test frame of the dataset or an uploaded colour image (and depth), a
  corruption and its severity (or missing depth); shown: the sensor depth, the corrupted depth,
  Recovery's repaired depth and GeomPrompt's prompt, the segmentations of the four routes
  (sensor depth, Recovery, GeomPrompt, auto), the router's verdict and route, the mIoU against
  the label and the latency of each stage (:mod:`geomprompt.app.explorer`);
* the stream player: the mixed-failure stream of ``geomprompt stream-eval`` played frame by
  frame, with the route of every frame on a timeline and the running mIoU of each fixed policy
  against auto (:mod:`geomprompt.app.player`).

Every segmentation is one call of :class:`geomprompt.Pipeline`, the class behind ``predict``.
The modules: :mod:`~geomprompt.app.config` (the command's flags), :mod:`~geomprompt.app.models`
(what the app serves: a demo folder or checkpoints), :mod:`~geomprompt.app.inputs` (reading and
checking frames and uploads), :mod:`~geomprompt.app.explorer`, :mod:`~geomprompt.app.player`,
:mod:`~geomprompt.app.render` (the images), :mod:`~geomprompt.app.page` (the layout),
:mod:`~geomprompt.app.cli` (the command).
"""
