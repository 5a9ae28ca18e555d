"""A task is what its scene file says: the instruction the environment parsed, and memory found by identity."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapvla.offline.library import LibraryError, MemoryLibrary
from mapvla.shared.schema import TaskIdentity, normalize_text

LIBRARY = Path(__file__).resolve().parents[1] / "artifacts" / "memory-libero10"


def test_normalize_text():
    assert normalize_text("  Put the Mug  on the plate. ") == "put the mug on the plate"


def test_library_finds_a_task_by_what_it_is_not_by_its_position():
    lib = MemoryLibrary.load(LIBRARY)
    book = lib.tasks[0].instruction
    # the same task found under another suite's id and in other spelling
    ident = TaskIdentity(book.upper() + ".", scene=None, suite="libero_10_swap", task_id=0)
    assert lib.task_position(ident) == 0
    # a task id of another suite pointing at a library task with another instruction is refused, with the list
    with pytest.raises(LibraryError, match="no task of the memory library is 'put the cream cheese.*library has"):
        lib.task_position(TaskIdentity("put the cream cheese in the bowl", suite="libero_10_task", task_id=5))


def test_scene_decides_when_both_sides_know_it():
    ident = TaskIdentity("open the drawer", scene="KITCHEN_SCENE3")
    assert ident.same_task("Open the drawer.", None)
    assert ident.same_task("open the drawer", "KITCHEN_SCENE3")
    assert not ident.same_task("open the drawer", "KITCHEN_SCENE4")


@pytest.mark.libero
def test_the_instruction_is_the_one_the_scene_states():
    # libero_10_lan keeps the registry's sentence but its BDDL files state paraphrases
    from mapvla.envs.libero.env import LiberoConfig, LiberoEnv

    env = LiberoEnv(LiberoConfig(suite="libero_10_lan", task_id=0, cameras=("agentview",), image_size=32))
    try:
        assert env.registry_instruction == "put both the alphabet soup and the tomato sauce in the basket"
        assert env.instruction == "place alphabet soup and tomato sauce into basket"
        assert env.identity == TaskIdentity(env.instruction, "LIVING_ROOM_SCENE2", "libero_10_lan", 0)
        obs = env.reset(init_state=0, render=False)
        assert obs.instruction == env.instruction
    finally:
        env.close()
