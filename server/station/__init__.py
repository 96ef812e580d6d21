"""The station as the service runs it: recorder subscriber, station manager, scripted collection, and
its policies (a checkpoint in process, or one served over a websocket: ``remote_policy``)."""
