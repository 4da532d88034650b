"""Test-session set-up."""


def pytest_configure(config):
    # The allocator setting every drake-grasp command uses (drake_grasp.allocator; DRAKE_GRASP_ALLOCATOR=default
    # keeps glibc's own), so that the tests run the code as the commands do.
    from drake_grasp.allocator import configure_from_environment

    configure_from_environment()
