"""All Ray code: the cluster (:mod:`.cluster`), Ray Data builds (:mod:`.data`), expert actors
(:mod:`.experts`), Train fits (:mod:`.fit`), evaluation actors (:mod:`.evaluate`), Tune trials
(:mod:`.trials`), their display (:mod:`.progress`) and the driver that runs studies through their
protocol (:mod:`.driver`). Every stage below it runs as plain Python in one process.
"""
