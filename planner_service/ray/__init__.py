"""Scale-out on Ray Serve: many planner replicas behind one HTTP endpoint.

router.py (vehicle affinity, in Ray's proxy), proxy.py (Ray's own failures as the service's errors, in Ray's
proxy), replica.py (the service's app in a Serve replica), metrics.py (every replica's series in one scrape),
deploy.py (the application, `serve run deploy/serve.yaml`, `planner-service serve --ray`). Nothing here is
imported by the single-process server; router.py and proxy.py import neither torch nor the app.
"""
