"""ROS-free pipeline nodes for ds_registration: sources of recorded frames (folders, ROS 1/2 bags),
meshing, remeshing, rigid ICP, Deep Shells, tracking and sinks, wired by YAML graphs in ``configs/``.

    from ros_free_nodes import Pipeline, load_graph
    report = Pipeline(load_graph("configs/pipeline_tracking.yaml")).run()

Command line: ``ds-registration pipeline run CONFIG.yaml``.
"""

from .graph import GraphError, Pipeline, PipelineError, RunReport, load_graph, run_graph_file
from .messages import END, Header, MeshMsg, PointCloudMsg, RegistrationMsg
from .catalogue import node_types
from .node import Node, NodeError, RunContext, Sink, Source, register

__all__ = [
    "GraphError", "Pipeline", "PipelineError", "RunReport", "load_graph", "run_graph_file",
    "END", "Header", "MeshMsg", "PointCloudMsg", "RegistrationMsg",
    "Node", "NodeError", "RunContext", "Sink", "Source", "node_types", "register",
]
