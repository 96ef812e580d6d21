"""Long-running work beside the API, each started by whoever needs it: the guidance-heatmap service
(build from a round's demos, store, overlay live frames) and the background video transcoder."""
