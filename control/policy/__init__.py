"""What proposes actions: the policy runner (chunks replanned at the policy rate) and the
tasks' scripted experts."""
