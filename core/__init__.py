"""The torch-free base every other part stands on: errors, reports, the dataset format, the ship frame, the bundle and its contract, topics, views, the tracker."""
